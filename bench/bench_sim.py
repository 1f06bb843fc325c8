"""Benchmark of the simulator: physics steps/s and real-time factor, camera render cost, frame encode cost.

    .venv/bin/python bench/bench_sim.py [--quick] [--zenoh]

Every robot runs random primitives of its body back to back (so contacts,
slip draws and humanoid steps are all exercised). "physics" steps the world
only; "physics+camera" also renders the default camera every step (30 Hz at
the default dt); those rows are the median of --repeats runs, since a shared
machine's load moves single runs by 10-20 %. One core: OpenCV is limited to
one thread. --zenoh adds the cost of publishing one frame through a loopback
router to a subscriber.
Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from protege.hardware.profiles import profile  # noqa: E402
from protege.sim.config import SimConfig  # noqa: E402
from protege.sim.harness import Harness  # noqa: E402
from protege.sim.node import encode_frame  # noqa: E402

BODIES = ("wheeled", "tank", "humanoid")
GOAL_RTF = 10.0  # 5 robots, 30 Hz camera, one core


def make_harness(n: int, seed: int = 0, camera: dict | None = None) -> Harness:
    robots = {f"r{i}": {"body": BODIES[i % 3], "hat": i} for i in range(n)}
    cfg = SimConfig.from_dict({"robots": robots, "cameras": {"main": camera or {}},
                               "episodes": {"time_limit": 0.0}})
    return Harness(cfg, seed=seed)


def drive(h: Harness, rng: np.random.Generator) -> None:
    """Start a random primitive on every robot that is idle."""
    for rid, body in h.world.bodies.items():
        if not h.busy(rid):
            h.execute(rid, str(rng.choice(sorted(profile(body.kind).primitives))))


def run(n: int, seconds: float, render: bool) -> dict:
    h = make_harness(n)
    rng = np.random.default_rng(1)
    steps = max(1, round(seconds / h.world.params.dt))
    render_s = 0.0
    if render:
        h.frame()  # warm-up: the static background and the marker bitmaps are drawn once per renderer
    t0 = time.perf_counter()
    for _ in range(steps):
        drive(h, rng)
        h.step()
        if render:
            r0 = time.perf_counter()
            h.frame()
            render_s += time.perf_counter() - r0
    wall = time.perf_counter() - t0
    sps = steps / wall
    return {"robots": n, "render": render, "steps": steps, "steps_per_s": sps,
            "rtf": sps * h.world.params.dt, "render_ms": 1000 * render_s / steps if render else 0.0}


def median_run(n: int, seconds: float, render: bool, repeats: int) -> dict:
    """The run with the median steps/s of `repeats` runs (the spread of all of them in `rtf_range`)."""
    runs = sorted((run(n, seconds, render) for _ in range(max(1, repeats))), key=lambda r: r["steps_per_s"])
    out = dict(runs[len(runs) // 2])
    out["repeats"] = len(runs)
    out["rtf_range"] = [runs[0]["rtf"], runs[-1]["rtf"]]
    return out


def encode_costs(frames: int) -> dict:
    h = make_harness(5)
    image = h.frame()
    out = {}
    for fmt in ("bgr8", "gray8", "jpeg", "png"):
        t0 = time.perf_counter()
        for _ in range(frames):
            data, _ = encode_frame(image, fmt)
        out[fmt] = {"ms": 1000 * (time.perf_counter() - t0) / frames, "kB": len(data) / 1000}
    return out


def zenoh_publish_costs(frames: int) -> dict:
    """Publish frames through a loopback router to one subscriber; ms per frame until received."""
    import threading

    from protege.runtime.messages import CameraFrame
    from protege.runtime.zconfig import client_settings, open_session, router_settings

    h = make_harness(5)
    image = h.frame()
    router = router_settings()
    out = {}
    with open_session(router), open_session(client_settings(router.listen[0])) as pub_s, \
            open_session(client_settings(router.listen[0])) as sub_s:
        got = threading.Semaphore(0)
        sub = sub_s.declare_subscriber("bench/frame", lambda s: got.release())
        pub = pub_s.declare_publisher("bench/frame")
        time.sleep(0.5)
        for fmt in ("bgr8", "gray8", "jpeg"):
            data, _ = encode_frame(image, fmt)
            payload = CameraFrame(0, 0.0, "main", image.shape[1], image.shape[0], fmt, data).encode()
            t0 = time.perf_counter()
            for _ in range(frames):
                pub.put(payload)
                got.acquire(timeout=5.0)
            out[fmt] = {"ms": 1000 * (time.perf_counter() - t0) / frames, "kB": len(payload) / 1000}
        sub.undeclare()
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short runs (a smoke test of the benchmark)")
    parser.add_argument("--zenoh", action="store_true", help="also measure frame publication over loopback zenoh")
    parser.add_argument("--repeats", type=int, default=3, help="runs per physics+camera row (the median is shown)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    seconds = 3.0 if args.quick else 20.0
    cam_seconds = 1.0 if args.quick else 5.0
    rows = []
    for n in (1, 5, 20):
        rows.append(run(n, seconds, render=False))
        rows.append(median_run(n, cam_seconds, True, args.repeats))
    enc = encode_costs(5 if args.quick else 20)
    pub = zenoh_publish_costs(5 if args.quick else 30) if args.zenoh else {}
    render_default = next(r["render_ms"] for r in rows if r["robots"] == 5 and r["render"])
    five_cam = next(r for r in rows if r["robots"] == 5 and r["render"])

    print(f"{'robots':>6} {'mode':<15} {'steps/s':>9} {'x real time':>11} {'(min-max)':>12} {'render ms/frame':>16}")
    for r in rows:
        mode = "physics+camera" if r["render"] else "physics"
        rms = f"{r['render_ms']:.2f}" if r["render"] else "-"
        spread = f"{r['rtf_range'][0]:.1f}-{r['rtf_range'][1]:.1f}" if "rtf_range" in r else "-"
        print(f"{r['robots']:>6} {mode:<15} {r['steps_per_s']:>9.0f} {r['rtf']:>11.1f} {spread:>12} {rms:>16}")
    print(f"\ncamera 1280x720, 5 robots: render {render_default:.2f} ms/frame")
    print("frame encode (5 robots, 1280x720): " + ", ".join(f"{k} {v['ms']:.2f} ms / {v['kB']:.0f} kB"
                                                           for k, v in enc.items()))
    if pub:
        print("zenoh publish->receive (loopback router): " + ", ".join(
            f"{k} {v['ms']:.2f} ms / {v['kB']:.0f} kB" for k, v in pub.items()))
    met = five_cam["rtf"] >= GOAL_RTF
    print(f"goal: 5 robots + 30 Hz camera >= {GOAL_RTF:.0f}x real time on one core: "
          f"{five_cam['rtf']:.1f}x -> {'MET' if met else 'NOT MET'}")
    print(json.dumps({"bench": "sim", "quick": args.quick, "rows": rows, "render_ms_1280x720_5robots": render_default,
                      "encode": enc, "zenoh_publish": pub, "goal_rtf": GOAL_RTF, "goal_met": met}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
