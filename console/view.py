"""`protege view`: a live web page of a running team, served on loopback by this process.

The page (one HTML file with its script inline: no external assets, nothing fetched from the internet)
polls ``/state`` and draws the field from above: every robot the vision server sees at its pose with its
hat id and heading, the ball, the piece the imitator last recognised for each demonstrator and what it
predicts next, each demonstrator's learning preference, the episode and the score. ``/camera/<cam>.jpg``
is the newest camera frame with the detections drawn on it, sized to fit the window.

The score is the referee's record: the outcomes in the sim's journal of the run (``state/sim-episodes.jsonl``
of the run folder the view found the team through), then each outcome event heard, one per episode; a view of a
team whose run folder it cannot read counts the outcomes it heard (the page says which).

Everything comes from the team's public keys (vision, imitator, episode), the same the imitator hears.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import IO, Any

import zenoh

from ..runtime.geometry import DEFAULT_FIELD, FieldSpec
from ..runtime.messages import (CameraFrame, DecodeError, DetectionFrame, EpisodeEvent, LearningPreference, Prediction,
                       Recognized)
from ..runtime.node import SIM_JOURNAL
from ..runtime.zconfig import LOOPBACK, ZenohSettings, open_session
from .launcher import OUTCOMES, read_journal, summarize_episodes


@dataclass(frozen=True)
class ViewParams:
    """Defaults of the web view."""

    host: str = LOOPBACK  # loopback only: the page shows a team's traffic to whoever reaches it
    port: int = 0  # 0 = any free port (printed)
    poll_ms: int = 200  # how often the page asks for the state
    camera_ms: int = 500  # how often the page reloads the camera image
    jpeg_quality: int = 70
    scale: float = 300.0  # SVG pixels per metre of field
    margin: float = 30.0  # SVG pixels around the field
    episode_query_timeout: float = 2.0  # s to wait for the sim's answer about the running episode at start
    stale_after: float = 3.0  # s (wall) without any sample before the page and the terminal say the team is quiet
    watch_period: float = 0.5  # s between the terminal's looks at whether the team went quiet
    # what the state's numbers are rounded to (the wire's floats carry 17 digits no one reads)
    position_digits: int = 4  # m: 0.1 mm
    time_digits: int = 3  # s: 1 ms
    angle_digits: int = 3  # rad: 0.001 rad


class FieldState:
    """The newest of everything the page shows, fed from zenoh callbacks (any thread)."""

    def __init__(self, field: FieldSpec = DEFAULT_FIELD, params: ViewParams = ViewParams(),
                 journal: Path | None = None) -> None:
        self.field = field
        self.params = params
        self.lock = threading.Lock()
        self.started = time.monotonic()
        self.last_sample: float | None = None  # time.monotonic() of the newest sample, None before any
        self.robots: dict[str, dict[str, Any]] = {}
        self.ball: dict[str, float] | None = None
        self.recognized: dict[str, dict[str, Any]] = {}
        self.prediction: dict[str, dict[str, Any]] = {}
        self.lp: dict[str, float] = {}
        self.episode: dict[str, Any] = {}
        self.outcomes: dict[int, str] = {}  # episode -> its outcome (goal, own_goal, timeout): the referee's record
        self.score_from = "heard since the view started"
        self.frames: dict[str, bytes] = {}  # camera -> newest frame payload (decoded only when asked for)
        self.detections: dict[str, DetectionFrame] = {}
        if journal is not None and journal.is_file():
            self.outcomes = {e["episode"]: e["outcome"] for e in summarize_episodes(read_journal(journal))["episodes"]
                             if e["outcome"] in OUTCOMES}
            self.score_from = f"the referee's journal, {journal}"

    def _pos(self, v: float) -> float:
        return round(v, self.params.position_digits)

    def _time(self, v: float) -> float:
        return round(v, self.params.time_digits)

    def heard(self) -> None:
        """A sample came (whatever it holds): the team is there."""
        with self.lock:
            self.last_sample = time.monotonic()

    def quiet_for(self) -> float:
        """s (wall) since the newest sample on any of the view's keys (since the view started, before any)."""
        with self.lock:
            last = self.started if self.last_sample is None else self.last_sample
        return time.monotonic() - last

    def stale(self) -> bool:
        """Nothing heard for ``params.stale_after`` s: the team stopped, or is not there."""
        return self.quiet_for() >= self.params.stale_after

    def on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        self.heard()
        try:
            if key.endswith("/frame") and "/camera/" in key:
                with self.lock:
                    self.frames[key.split("/camera/")[1].split("/")[0]] = payload
            elif key.endswith("/detections"):
                self._detections(DetectionFrame.decode(payload))
            elif key.endswith("/recognized"):
                r = Recognized.decode(payload)
                with self.lock:
                    self.recognized[r.demonstrator] = {"label": r.label, "start_t": self._time(r.start_t),
                                                       "end_t": self._time(r.end_t)}
            elif key.endswith("/prediction"):
                p = Prediction.decode(payload)
                with self.lock:
                    self.prediction[p.demonstrator] = {"item": p.item, "confidence": round(p.confidence, 2)}
            elif key.endswith("/lp"):
                lp = LearningPreference.decode(payload)
                with self.lock:
                    self.lp = {k: round(v, 3) for k, v in lp.lp.items()}
            elif key.endswith("/episode"):
                self._episode(EpisodeEvent.decode(payload))
        except DecodeError:
            return  # not what this key carries: the page keeps what it had

    def _detections(self, det: DetectionFrame) -> None:
        # t: the frame's capture time, so a drawn robot can be matched to the robot/<id>/pose of the same frame
        robots = {(r.id or f"hat{r.hat}"): {"hat": r.hat, "x": self._pos(r.x), "y": self._pos(r.y),
                                             "theta": round(r.theta, self.params.angle_digits),
                                             "confidence": round(r.confidence, 2), "t": self._time(det.t_capture)}
                  for r in det.robots}
        ball = max(det.balls, key=lambda b: b.confidence, default=None)
        with self.lock:
            self.detections[det.camera] = det
            self.robots = robots
            self.ball = None if ball is None else {"x": self._pos(ball.x), "y": self._pos(ball.y)}

    def _episode(self, ev: EpisodeEvent) -> None:
        with self.lock:
            # episode: as on the wire (from 0); the page shows it counted from 1, as the sim's and launcher's lines
            self.episode = {"episode": ev.episode, "event": ev.event, "robot": ev.robot, "t": self._time(ev.t)}
            if ev.event in OUTCOMES:  # one outcome per episode: an event heard twice, or also journaled, counts once
                self.outcomes[ev.episode] = ev.event

    def score(self) -> dict[str, int]:
        """Goals and own goals of the run so far (call with the lock held)."""
        outcomes = list(self.outcomes.values())
        return {"goal": outcomes.count("goal"), "own_goal": outcomes.count("own_goal")}

    def snapshot(self) -> dict[str, Any]:
        quiet = self.quiet_for()
        with self.lock:
            return {"quiet_for": round(quiet, 1), "stale": quiet >= self.params.stale_after,
                    "field": {"length": self.field.length, "width": self.field.width,
                              "goal_width": self.field.goal_width},
                    "robots": dict(self.robots), "ball": self.ball, "recognized": dict(self.recognized),
                    "prediction": dict(self.prediction), "lp": dict(self.lp), "episode": dict(self.episode),
                    "score": self.score(), "score_from": self.score_from, "cameras": sorted(self.frames)}

    def camera_jpeg(self, camera: str, quality: int) -> bytes | None:
        """The newest frame of `camera` as JPEG with each detected hat and the ball circled, or None."""
        import cv2
        import numpy as np

        with self.lock:
            payload, det = self.frames.get(camera), self.detections.get(camera)
        if payload is None:
            return None
        try:
            frame = CameraFrame.decode(payload)
        except DecodeError:
            return None
        if frame.format in ("jpeg", "png"):
            image = cv2.imdecode(np.frombuffer(frame.data, np.uint8), cv2.IMREAD_COLOR)
        else:
            channels = 3 if frame.format == "bgr8" else 1
            image = np.frombuffer(frame.data, np.uint8).reshape(frame.height, frame.width, channels)
            image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if channels == 1 else image.copy()
        if image is None:
            return None
        if det is not None:
            for r in det.robots:
                centre = (int(round(r.px)), int(round(r.py)))
                cv2.circle(image, centre, 18, (0, 255, 0), 2)
                cv2.putText(image, f"{r.id or '?'} #{r.hat}", (centre[0] + 20, centre[1]), cv2.FONT_HERSHEY_SIMPLEX,
                            0.6, (0, 255, 0), 2)
            for b in det.balls:
                cv2.circle(image, (int(round(b.px)), int(round(b.py))), 10, (0, 140, 255), 2)
        ok, jpeg = cv2.imencode(".jpg", image, [int(cv2.IMWRITE_JPEG_QUALITY), quality])
        return jpeg.tobytes() if ok else None


def page(params: ViewParams = ViewParams()) -> str:
    """The page: SVG field + camera image + LP bars, redrawn from /state (field metres -> SVG pixels:
    ``X = margin + (x + length/2) * scale``, ``Y = margin + (width/2 - y) * scale``)."""
    return _PAGE.replace("@POLL@", str(params.poll_ms)).replace("@CAMERA@", str(params.camera_ms)) \
        .replace("@SCALE@", str(params.scale)).replace("@MARGIN@", str(params.margin))


_PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>protege view</title>
<style>
body { font-family: sans-serif; margin: 12px; background: #f4f4f4; }
#top { display: flex; gap: 16px; align-items: flex-start; flex-wrap: wrap; }
svg { background: #2e7d32; max-width: 100%; height: auto; }
.robot text { fill: white; font-size: 13px; }
#side div.bar { height: 12px; background: #1565c0; }
#camera { max-width: 100%; border: 1px solid #999; display: block; }
</style></head>
<body>
<h3 id="episode">waiting for the team...</h3>
<p id="stale" style="color: #b71c1c; font-weight: bold"></p>
<div id="top">
  <svg id="field" xmlns="http://www.w3.org/2000/svg"></svg>
  <div><img id="camera" alt="no camera frame yet"></div>
  <div id="side"><h4>learning preference</h4><div id="lps"></div><h4>recognised / predicted</h4><div id="pieces"></div></div>
</div>
<script>
const SCALE = @SCALE@, MARGIN = @MARGIN@;
const NS = "http://www.w3.org/2000/svg";
function el(tag, attrs, parent) {
  const e = document.createElementNS(NS, tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (parent) parent.appendChild(e);
  return e;
}
function X(f, x) { return MARGIN + (x + f.length / 2) * SCALE; }
function Y(f, y) { return MARGIN + (f.width / 2 - y) * SCALE; }
// the camera image fits the window: as tall as the space left below its top (at least a strip), as wide as the page
function fit() {
  const img = document.getElementById("camera"), top = img.getBoundingClientRect().top + window.scrollY;
  img.style.maxHeight = Math.max(120, window.innerHeight - top - 16) + "px";
  const r = img.getBoundingClientRect();
  img.dataset.bottom = Math.round(r.bottom + window.scrollY); img.dataset.right = Math.round(r.right);
  img.dataset.window = window.innerWidth + "x" + window.innerHeight;
}
window.addEventListener("resize", fit);
function draw(s) {
  const f = s.field, svg = document.getElementById("field");
  const w = f.length * SCALE + 2 * MARGIN, hgt = f.width * SCALE + 2 * MARGIN;
  svg.setAttribute("width", w); svg.setAttribute("height", hgt); svg.setAttribute("viewBox", "0 0 " + w + " " + hgt);
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  el("rect", {x: MARGIN, y: MARGIN, width: f.length * SCALE, height: f.width * SCALE, fill: "none",
              stroke: "white", "stroke-width": 2}, svg);
  el("line", {x1: X(f, 0), y1: MARGIN, x2: X(f, 0), y2: MARGIN + f.width * SCALE, stroke: "white"}, svg);
  for (const side of [-1, 1]) {
    el("rect", {x: side < 0 ? MARGIN - 12 : MARGIN + f.length * SCALE, y: Y(f, f.goal_width / 2), width: 12,
                height: f.goal_width * SCALE, fill: side < 0 ? "#1565c0" : "#fdd835"}, svg);
  }
  for (const id in s.robots) {
    const r = s.robots[id];
    const g = el("g", {id: "robot-" + id, class: "robot", "data-x": r.x, "data-y": r.y, "data-theta": r.theta,
                       "data-hat": r.hat, "data-t": r.t, transform: "translate(" + X(f, r.x) + "," + Y(f, r.y) + ")"}, svg);
    el("circle", {r: 0.06 * SCALE, fill: "#263238", stroke: "white"}, g);
    el("line", {x1: 0, y1: 0, x2: Math.cos(r.theta) * 0.08 * SCALE, y2: -Math.sin(r.theta) * 0.08 * SCALE,
                stroke: "yellow", "stroke-width": 3}, g);
    const t = el("text", {x: 0.07 * SCALE, y: -0.05 * SCALE}, g);
    t.textContent = id + " #" + r.hat + (s.prediction[id] ? " -> " + s.prediction[id].item : "");
  }
  if (s.ball) {
    el("circle", {id: "ball", "data-x": s.ball.x, "data-y": s.ball.y, cx: X(f, s.ball.x), cy: Y(f, s.ball.y),
                  r: 0.03 * SCALE, fill: "orange"}, svg);
  }
  const lps = document.getElementById("lps");
  lps.innerHTML = "";
  for (const d of Object.keys(s.lp).sort()) {
    const row = document.createElement("div");
    row.id = "lp-" + d; row.dataset.lp = s.lp[d];
    row.textContent = d + " " + s.lp[d].toFixed(2);
    const bar = document.createElement("div"); bar.className = "bar"; bar.style.width = (s.lp[d] * 200) + "px";
    row.appendChild(bar); lps.appendChild(row);
  }
  const pieces = document.getElementById("pieces");
  pieces.innerHTML = "";
  const who = new Set(Object.keys(s.recognized).concat(Object.keys(s.prediction)));
  for (const d of Array.from(who).sort()) {
    const row = document.createElement("div"); row.id = "piece-" + d;
    const r = s.recognized[d], p = s.prediction[d];
    row.textContent = d + ": " + (r ? r.label : "-") + " / next " + (p ? p.item + " (" + p.confidence + ")" : "-");
    pieces.appendChild(row);
  }
  const e = s.episode, h = document.getElementById("episode");
  // the wire counts episodes from 0; the page from 1, as the sim's and the launcher's lines do
  h.textContent = (e.episode !== undefined ? "episode " + (e.episode + 1) + (e.robot ? " " + e.robot : "") + ": " + e.event +
                   " at " + e.t + " s" : "no episode yet") +
                  " | goals " + s.score.goal + ", own goals " + s.score.own_goal;
  h.dataset.goals = s.score.goal; h.title = "score from " + s.score_from;
  const stale = document.getElementById("stale");
  stale.textContent = s.stale ? "no data for " + Math.round(s.quiet_for) + " s: is the team running?" : "";
  stale.dataset.stale = s.stale;
  if (s.cameras.length && !window.cameraTimer) {
    const img = document.getElementById("camera");
    const reload = () => { img.src = "/camera/" + s.cameras[0] + ".jpg?" + Date.now(); };
    img.addEventListener("load", fit);
    reload(); window.cameraTimer = setInterval(reload, @CAMERA@);
  }
  fit();
}
async function poll() {
  try { draw(await (await fetch("/state")).json()); document.body.dataset.updated = Date.now(); }
  catch (err) { document.getElementById("episode").textContent = "lost the view server: " + err; }
}
poll(); setInterval(poll, @POLL@);
</script></body></html>
"""


class _Handler(BaseHTTPRequestHandler):
    state: FieldState
    params: ViewParams

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        return  # one line per image request would drown the terminal

    def _send(self, code: int, ctype: str, body: bytes) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self) -> None:  # noqa: N802 - http.server's name
        path = self.path.split("?", 1)[0]
        if path == "/":
            self._send(200, "text/html; charset=utf-8", page(self.params).encode())
        elif path == "/state":
            self._send(200, "application/json", json.dumps(self.state.snapshot()).encode())
        elif path.startswith("/camera/") and path.endswith(".jpg"):
            jpeg = self.state.camera_jpeg(path[len("/camera/"):-len(".jpg")], self.params.jpeg_quality)
            if jpeg is None:
                self._send(404, "text/plain", b"no frame from that camera yet")
            else:
                self._send(200, "image/jpeg", jpeg)
        else:
            self._send(404, "text/plain", b"not here")


class ViewServer:
    """The web view of one team: its zenoh subscriptions and its HTTP server (loopback)."""

    def __init__(self, settings: ZenohSettings, prefix: str, params: ViewParams = ViewParams(),
                 field: FieldSpec = DEFAULT_FIELD, run: Path | None = None) -> None:
        self.state = FieldState(field, params, None if run is None else Path(run) / "state" / SIM_JOURNAL)
        self.params = params
        handler = type("Handler", (_Handler,), {"state": self.state, "params": params})
        self.httpd = ThreadingHTTPServer((params.host, params.port), handler)
        self.httpd.daemon_threads = True
        self.session = open_session(settings)
        keys = [f"{prefix}/vision/*/detections", f"{prefix}/imitator/*/recognized", f"{prefix}/imitator/*/prediction",
                f"{prefix}/imitator/*/lp", f"{prefix}/episode", f"{prefix}/camera/*/frame"]
        self.subs = [self.session.declare_subscriber(k, self.state.on_sample) for k in keys]
        try:  # the running episode's events, from the sim's episode queryable (a view started mid-episode)
            for reply in self.session.get(f"{prefix}/episode", timeout=params.episode_query_timeout):
                if reply.ok is not None:
                    self.state.on_sample(reply.ok)
        except zenoh.ZError:
            pass
        self.thread = threading.Thread(target=self.httpd.serve_forever, name="view-http", daemon=True)

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}/"

    def start(self) -> "ViewServer":
        self.thread.start()
        return self

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        for sub in self.subs:
            sub.undeclare()
        self.session.close()

    def __enter__(self) -> "ViewServer":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()


def serve(settings: ZenohSettings, prefix: str, *, params: ViewParams = ViewParams(), out: IO[str] = sys.stdout,
          stop: threading.Event | None = None, run: Path | None = None) -> None:
    """Serve the view until `stop` (or Ctrl-C), printing its address; `run`: the team's run folder (its field and
    its referee's journal, for the score)."""
    from .tools import run_field

    stop = stop or threading.Event()
    with ViewServer(settings, prefix, params, (run_field(run) if run else None) or DEFAULT_FIELD, run) as view:
        say(out, f"protege view: {view.url} (Ctrl-C stops)")
        try:
            watch_quiet(view.state, stop, out, params)
        except KeyboardInterrupt:
            pass


def say(out: IO[str], line: str) -> None:
    out.write(line + "\n")
    out.flush()


def watch_quiet(state: FieldState, stop: threading.Event, out: IO[str], params: ViewParams = ViewParams()) -> None:
    """Until `stop`: say once on `out` when the team goes quiet (no sample for ``stale_after`` s), and once
    when it is heard again, as the page does, so a terminal left open tells it too."""
    quiet = False
    while not stop.wait(params.watch_period):
        if state.stale() != quiet:
            quiet = not quiet
            say(out, f"protege view: no data for {params.stale_after:g} s: is the team running?" if quiet
                else "protege view: hearing the team again")
