"""protege view: the state it serves follows the team's keys, and a real headless browser draws each robot
where its pose says (Debian's chromium; skipped with the reason when it is not installed)."""

import json
import math
import re
import shutil
import subprocess
import urllib.request

import numpy as np
import pytest

from protege.runtime.geometry import DEFAULT_FIELD
from protege.runtime.messages import (BallDetection, CameraFrame, DetectionFrame, EpisodeEvent, LearningPreference,
                                      Prediction, RobotDetection)
from protege.runtime.view import ViewParams, ViewServer
from protege.runtime.zconfig import client_settings, open_session

from conftest import wait_until

ROBOTS = [RobotDetection("tank", 2, 0.5, -0.25, math.pi / 2, 0.9, 100.0, 80.0),
          RobotDetection("imitator", 0, -0.8, 0.4, 0.0, 0.95, 40.0, 30.0)]


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as reply:
        return reply.read()


def _publish(session) -> None:
    det = DetectionFrame(seq=1, t_capture=3.0, t_sent=3.01, camera="main", robots=ROBOTS,
                         balls=[BallDetection(0.1, 0.2, 0.8, 60.0, 50.0)])
    session.put("protege/viewt/vision/main/detections", det.encode())
    session.put("protege/viewt/imitator/imitator/lp",
                LearningPreference(t=3.0, imitator="imitator", lp={"tank": 0.7, "saboteur": 0.2}).encode())
    session.put("protege/viewt/imitator/imitator/prediction",
                Prediction(t=3.0, imitator="imitator", demonstrator="tank", item="forward", confidence=0.8).encode())
    for _ in range(2):  # an event heard twice counts once
        session.put("protege/viewt/episode", EpisodeEvent(episode=4, event="goal", t=26.6, robot="tank").encode())
    pixels = np.zeros((120, 160, 3), np.uint8)
    session.put("protege/viewt/camera/main/frame",
                CameraFrame(seq=1, t_capture=3.0, camera="main", width=160, height=120, format="bgr8",
                            data=pixels.tobytes()).encode())


@pytest.fixture
def view(router):
    settings = client_settings(router)
    with ViewServer(settings, "protege/viewt", ViewParams()) as server, open_session(settings) as session:
        def ready() -> bool:
            _publish(session)
            state = json.loads(_get(server.url + "state"))
            return bool(state["robots"]) and bool(state["lp"]) and bool(state["cameras"]) and bool(state["episode"])
        assert wait_until(ready, 20)
        yield server


@pytest.mark.integration
def test_the_view_serves_the_state_and_a_camera_image(view):
    state = json.loads(_get(view.url + "state"))
    assert state["robots"]["tank"] == {"hat": 2, "x": 0.5, "y": -0.25, "theta": round(math.pi / 2, 3),
                                       "confidence": 0.9}
    assert state["ball"] == {"x": 0.1, "y": 0.2} and state["lp"]["tank"] == 0.7
    assert state["prediction"]["tank"]["item"] == "forward"
    assert state["episode"]["episode"] == 4 and state["score"]["goal"] == 1
    jpeg = _get(view.url + "camera/main.jpg")
    import cv2

    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == (120, 160, 3) and image[80, 100 + 18].max() > 100  # the tank's detection circle drawn
    html = _get(view.url).decode()
    assert "<script>" in html and "http://" not in html.replace('"http://www.w3.org/2000/svg"', "")  # no assets


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("no headless browser: install Debian's chromium (apt-get install chromium) to run this test")


@pytest.mark.integration
def test_a_headless_browser_draws_each_robot_where_its_pose_says(view, tmp_path):
    browser = _chromium()
    dom = subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path}",
                          "--virtual-time-budget=3000", "--dump-dom", view.url],
                         capture_output=True, text=True, timeout=120).stdout
    params = ViewParams()
    for robot in ROBOTS:
        m = re.search(rf'<g id="robot-{robot.id}"[^>]*transform="translate\(([-\d.]+),([-\d.]+)\)"', dom)
        assert m, f"robot {robot.id} not drawn:\n{dom[:3000]}"
        x_px = params.margin + (robot.x + DEFAULT_FIELD.length / 2) * params.scale
        y_px = params.margin + (DEFAULT_FIELD.width / 2 - robot.y) * params.scale
        assert abs(float(m.group(1)) - x_px) < 0.5 and abs(float(m.group(2)) - y_px) < 0.5
        assert f"{robot.id} #{robot.hat}" in dom
    assert re.search(r'id="ball"[^>]*data-x="0.1"', dom) or re.search(r'data-x="0.1"[^>]*id="ball"', dom)
    assert 'id="lp-tank" data-lp="0.7"' in dom and "tank #2 -&gt; forward" in dom
    assert "episode 4 tank: goal at 26.6 s" in dom and "goals 1" in dom
