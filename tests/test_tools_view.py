"""protege view: the state it serves follows the team's keys, and a real headless browser draws each robot
where its pose says (Debian's chromium; skipped with the reason when it is not installed), also for a
launched team's robots seen through its camera and vision server."""

import io
import json
import math
import re
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from protege.runtime.geometry import DEFAULT_FIELD
from protege.console.launcher import Launcher
from protege.runtime.messages import (BallDetection, CameraFrame, DetectionFrame, EpisodeEvent, LearningPreference,
                                      Prediction, RobotDetection, RobotPose)
from protege.console.team import load_team
from protege.console.view import ViewParams, ViewServer
from protege.runtime.zconfig import client_settings, open_session

from conftest import TEAMS, wait_until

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
                                       "confidence": 0.9, "t": 3.0}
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


def _dump_dom(browser: str, url: str, profile, window: tuple[int, int] | None = None) -> str:
    """The page's DOM after its script ran for 3 s of (virtual) time, from headless chromium in a fresh profile
    (a directory of its own under `profile`), with nothing of its own on the network (no updates, no sync)."""
    import tempfile

    Path(profile).mkdir(parents=True, exist_ok=True)
    fresh = tempfile.mkdtemp(prefix="chromium-", dir=profile)
    size = [f"--window-size={window[0]},{window[1]}"] if window else []
    return subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                           "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={fresh}",
                           *size, "--virtual-time-budget=3000", "--dump-dom", url],
                          capture_output=True, text=True, timeout=120).stdout


#: a drawn robot: its id, capture time (data-t) and SVG translation
DRAWN = re.compile(r'<g id="robot-([\w-]+)"[^>]*?data-t="([-\d.e]+)"[^>]*transform="translate\(([-\d.]+),([-\d.]+)\)"')


def _drawn(dom: str, params: ViewParams = ViewParams()) -> dict[str, tuple[float, float, float]]:
    """robot -> (capture time, x, y in field metres) of each robot the page drew, read back from its SVG pixels."""
    out = {}
    for robot, t, x_px, y_px in DRAWN.findall(dom):
        x = (float(x_px) - params.margin) / params.scale - DEFAULT_FIELD.length / 2
        y = DEFAULT_FIELD.width / 2 - (float(y_px) - params.margin) / params.scale
        out[robot] = (float(t), x, y)
    return out


@pytest.mark.integration
def test_a_headless_browser_draws_each_robot_where_its_pose_says(view, tmp_path):
    browser = _chromium()
    dom = _dump_dom(browser, view.url, tmp_path)
    drawn = _drawn(dom)
    for robot in ROBOTS:
        assert robot.id in drawn, f"robot {robot.id} not drawn:\n{dom[:3000]}"
        t, x, y = drawn[robot.id]
        assert t == 3.0 and abs(x - robot.x) < 0.5 / ViewParams().scale and abs(y - robot.y) < 0.5 / ViewParams().scale
        assert f"{robot.id} #{robot.hat}" in dom
    assert re.search(r'id="ball"[^>]*data-x="0.1"', dom) or re.search(r'data-x="0.1"[^>]*id="ball"', dom)
    assert 'id="lp-tank" data-lp="0.7"' in dom and "tank #2 -&gt; forward" in dom
    assert "episode 5 tank: goal at 26.6 s" in dom and "goals 1" in dom  # the wire's episode 4, counted from 1


@pytest.mark.integration
def test_the_camera_image_fits_a_900_px_window(view, router, tmp_path):
    """In a 900 x 900 window the sim's 1280 x 720 camera image ends inside the window, below the field (it used to
    run off it)."""
    import cv2

    browser = _chromium()
    big = CameraFrame(seq=2, t_capture=3.1, camera="main", width=1280, height=720, format="bgr8",
                      data=np.zeros((720, 1280, 3), np.uint8).tobytes())
    with open_session(client_settings(router)) as session:
        def shows_the_big_frame() -> bool:
            session.put("protege/viewt/camera/main/frame", big.encode())
            jpeg = cv2.imdecode(np.frombuffer(_get(view.url + "camera/main.jpg"), np.uint8), cv2.IMREAD_COLOR)
            return jpeg.shape[1] == 1280
        assert wait_until(shows_the_big_frame, 20)
    dom = _dump_dom(browser, view.url, tmp_path, window=(900, 900))
    img = re.search(r'<img id="camera"[^>]*>', dom)
    assert img, dom[:3000]
    attrs = dict(re.findall(r'data-([a-z]+)="([^"]*)"', img.group(0)))
    width, height = map(int, attrs["window"].split("x"))  # the page's own view of it (headless keeps some chrome)
    assert width == 900 and 0 < height <= 900, img.group(0)
    assert 0 < int(attrs["bottom"]) <= height and 0 < int(attrs["right"]) <= width, img.group(0)


def test_the_score_is_the_referees_record_not_what_the_page_heard(tmp_path):
    """A view opened in episode 5 of a run with 2 goals and 1 own goal behind it shows them (from the sim's journal),
    and counts each episode's outcome once more as it is heard, whether the journal has it yet or not."""
    from protege.console.view import FieldState

    journal = tmp_path / "state" / "sim-episodes.jsonl"
    journal.parent.mkdir()
    lines = [{"format": "protege-sim-journal", "version": 1}]
    for i, outcome in enumerate(["goal", "own_goal", "goal", "timeout"]):
        lines += [{"event": "start", "episode": i, "robot": "tank"},
                  {"event": outcome, "episode": i, "robot": "tank", "episode_t": 20.0 + i}]
    lines.append({"event": "start", "episode": 4, "robot": "tank"})
    journal.write_text("".join(json.dumps(line) + "\n" for line in lines))
    state = FieldState(journal=journal)
    assert state.snapshot()["score"] == {"goal": 2, "own_goal": 1} and "journal" in state.snapshot()["score_from"]
    state._episode(EpisodeEvent(episode=2, event="goal", t=22.0, robot="tank"))  # journaled already: once
    state._episode(EpisodeEvent(episode=4, event="goal", t=30.0, robot="tank"))  # the one playing now
    state._episode(EpisodeEvent(episode=4, event="goal", t=30.0, robot="tank"))  # heard twice
    assert state.snapshot()["score"] == {"goal": 3, "own_goal": 1}
    assert FieldState().snapshot()["score"] == {"goal": 0, "own_goal": 0}  # no run folder: what it hears


@pytest.mark.integration
def test_the_page_says_when_the_team_is_quiet(router, tmp_path):
    browser = _chromium()
    settings = client_settings(router)
    with ViewServer(settings, "protege/quiet", ViewParams(stale_after=0.5)) as server:
        assert wait_until(lambda: json.loads(_get(server.url + "state"))["stale"], 10)
        dom = _dump_dom(browser, server.url, tmp_path)
        notice = re.compile(r'<p id="stale"[^>]*>no data for \d+ s: is the team running\?</p>')
        assert notice.search(dom) and 'data-stale="true"' in dom, dom[:3000]
        stop = threading.Event()

        def talk() -> None:  # the team is back: an event every 0.1 s
            with open_session(settings) as session:
                while not stop.wait(0.1):
                    session.put("protege/quiet/episode", EpisodeEvent(episode=0, event="start", t=1.0).encode())
        talker = threading.Thread(target=talk)
        talker.start()
        try:
            assert wait_until(lambda: not json.loads(_get(server.url + "state"))["stale"], 10)
            dom = _dump_dom(browser, server.url, tmp_path)
        finally:
            stop.set()
            talker.join(timeout=10)
    assert not notice.search(dom) and 'data-stale="false"' in dom and "episode 1: start at 1 s" in dom, dom[:3000]


def test_the_state_rounds_what_no_one_reads():
    from protege.console.view import FieldState

    state = FieldState()
    robot = RobotDetection("tank", 2, 0.123456789012, -0.98765432101, 1.23456789, 0.912345, 100.0, 80.0)
    state._detections(DetectionFrame(seq=1, t_capture=54.199999945799995, t_sent=54.2, camera="main",
                                     robots=[robot], balls=[BallDetection(0.11111111, -0.2222222, 0.8)]))
    state._episode(EpisodeEvent(episode=2, event="goal", t=26.600000000000001234, robot="tank"))
    snap = state.snapshot()
    assert snap["robots"]["tank"] == {"hat": 2, "x": 0.1235, "y": -0.9877, "theta": 1.235, "confidence": 0.91,
                                      "t": 54.2}  # 0.1 mm, 0.001 rad, 1 ms
    assert snap["ball"] == {"x": 0.1111, "y": -0.2222} and snap["episode"]["t"] == 26.6
    assert snap["episode"]["episode"] == 2  # as on the wire; the page adds 1
    assert len(json.dumps(snap)) < 700


def test_the_view_says_once_when_the_team_goes_quiet_and_when_it_is_back():
    from protege.console.view import FieldState, watch_quiet

    params = ViewParams(stale_after=0.3, watch_period=0.05)
    state, out, stop = FieldState(params=params), io.StringIO(), threading.Event()
    assert not state.stale() and not state.snapshot()["stale"]
    watcher = threading.Thread(target=watch_quiet, args=(state, stop, out, params))
    watcher.start()
    try:
        assert wait_until(lambda: "no data for 0.3 s: is the team running?" in out.getvalue(), 10)
        assert state.snapshot()["stale"] and state.snapshot()["quiet_for"] >= 0.3
        state.heard()
        assert wait_until(lambda: "hearing the team again" in out.getvalue(), 10)
        assert not state.snapshot()["stale"]
        assert wait_until(lambda: out.getvalue().count("no data for") == 2, 10)  # quiet again: said again, once
    finally:
        stop.set()
        watcher.join(timeout=10)
    assert out.getvalue().count("hearing the team again") == 1


#: Drawn within this of the pose the vision server reported for the same camera frame (the state rounds to
#: 0.1 mm, the SVG to a fraction of a pixel at 300 px/m).
TOLERANCE_MM = 5.0


@pytest.mark.integration
def test_a_headless_browser_draws_a_launched_teams_robots_where_their_poses_say(tmp_path):
    """The small team's sim, vision server and two demonstrators on the sim clock: the page (headless chromium)
    draws every robot the team's robot/<id>/pose keys report, each where the pose of the same camera frame says."""
    browser = _chromium()  # skips before the launch where there is no browser
    team = load_team(TEAMS / "small.toml", ["clock.mode=sim", "clock.join_timeout=1"])
    launcher = Launcher(team, tmp_path / "run", echo=io.StringIO(), only=["sim", "vision-main", "tank", "saboteur"])
    launcher.start()
    try:
        settings = client_settings(launcher.endpoint)
        poses: dict[str, dict[float, RobotPose]] = {}  # robot -> capture time -> its pose from that frame
        lock = threading.Lock()

        def on_pose(sample) -> None:
            pose = RobotPose.decode(sample.payload.to_bytes())
            with lock:  # by its capture time to 1 ms, as the view's state gives it
                poses.setdefault(pose.robot, {})[round(pose.t_capture, 3)] = pose

        with open_session(settings) as session, ViewServer(settings, "protege/small") as view:
            sub = session.declare_subscriber("protege/small/robot/*/pose", on_pose)
            assert wait_until(lambda: {"tank", "saboteur"} <= set(json.loads(_get(view.url + "state"))["robots"]),
                              90), launcher.run_dir
            failures: list[str] = []

            def drawn_where_posed() -> bool:
                """One page load: every robot with poses is drawn, at the pose of the frame it was drawn from."""
                t_load = time.monotonic()
                drawn = _drawn(_dump_dom(browser, view.url, tmp_path / "profile"))
                with lock:
                    reported = {r for r, by_t in poses.items() if by_t}
                problems = [f"{r} not drawn" for r in sorted(reported - set(drawn))]
                for robot, (t, x, y) in drawn.items():
                    # the pose of that frame reaches this subscriber about when the detections reach the view
                    wait_until(lambda: t in poses.get(robot, {}), 5)
                    with lock:
                        pose = poses.get(robot, {}).get(t)
                    if pose is None:
                        problems.append(f"{robot}: no robot/{robot}/pose for the frame of t={t}")
                    elif math.hypot(x - pose.x, y - pose.y) * 1000 > TOLERANCE_MM:
                        problems.append(f"{robot}: drawn at ({x:.4f}, {y:.4f}), posed at ({pose.x:.4f}, {pose.y:.4f})")
                failures.append(f"load at {t_load:.1f}: {problems or 'ok'}; drawn {drawn}")
                return not problems and reported <= set(drawn) and len(drawn) >= 2

            # a frame in which the vision server misses a hat draws one robot fewer: another page load then
            assert wait_until(drawn_where_posed, 60, interval=0.0), "\n".join(failures)
            sub.undeclare()
    finally:
        launcher.stop()
