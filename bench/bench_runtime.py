"""Runtime layer cost: latency and throughput of protege's pub/sub path vs bare zenoh-python.

Two processes on loopback through a router process. Payloads are detection-frame
sized (a DetectionFrame with 5 robots and a ball). For each mode:

- latency: ping-pong; one-way latency = round trip / 2 (p50, p99);
- throughput: the sender publishes as fast as it can for a few seconds; the
  receiver counts what it decoded and handled (messages/s), and the CPU its
  process spent per message (µs: zenoh's threads and Python's; unlike the rate,
  hardly moved by what else runs on the machine).

"runtime" = Node.publisher/put (typed, encoded) -> Node.subscribe (decode on the
zenoh thread, dispatch on the node thread) -> handler. "bare" = session.put of
the same bytes -> subscriber callback, no decoding (the issue's reference).
"msgpack" = what a user of zenoh-python alone would write: msgpack.packb of a
dict -> put -> callback -> msgpack.unpackb, no validation, no thread hop.
Prints a table and one JSON line.

    python bench/bench_runtime.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time

import msgpack
import zenoh

from protege.runtime.keys import Keys
from protege.runtime.zconfig import wait_for_port
from protege.runtime.messages import BallDetection, DetectionFrame, RobotDetection
from protege.runtime.node import Node
from protege.runtime.zconfig import LOOPBACK, client_settings, free_port, open_session, tcp_endpoint

KEYS = Keys("bench")
MODES = ("bare", "msgpack", "runtime")
PING, PONG, FLOOD, DONE = (f"{KEYS.prefix}/{k}" for k in ("ping", "pong", "flood", "done"))


def frame(seq: int) -> DetectionFrame:
    robots = [RobotDetection(f"robot{i}", i, 0.1 * i, -0.2 * i, 0.3 * i, 0.97, 100.0 + i, 200.0 + i) for i in range(5)]
    return DetectionFrame(seq=seq, t_capture=time.perf_counter(), t_sent=time.perf_counter(), camera="main",
                          robots=robots, balls=[BallDetection(0.5, 0.25, 0.9, 640.0, 360.0)])


# ------------------------------------------------------------------ echo side (a separate process)
def run_echo(mode: str, endpoint: str, duration: float) -> None:
    settings = client_settings(endpoint)
    flood_count = [0]
    if mode in ("bare", "msgpack"):
        unpack = mode == "msgpack"
        with open_session(settings) as s:
            pong = s.declare_publisher(PONG)
            done = s.declare_publisher(DONE)

            def on_ping(sample: zenoh.Sample) -> None:
                if unpack:
                    pong.put(msgpack.packb(msgpack.unpackb(sample.payload.to_bytes())))
                else:
                    pong.put(sample.payload)

            s.declare_subscriber(PING, on_ping)

            def on_flood(sample: zenoh.Sample) -> None:
                if unpack:
                    msgpack.unpackb(sample.payload.to_bytes())
                flood_count[0] += 1

            s.declare_subscriber(FLOOD, on_flood)
            _report_floods(done.put, flood_count, duration)
        return
    with Node("echo", keys=KEYS, zenoh_settings=settings) as node:
        pong_pub = node.publisher(PONG, DetectionFrame)
        done_pub = node.session.declare_publisher(DONE)
        node.subscribe(PING, DetectionFrame, lambda msg, key: pong_pub.put(msg))

        def on_flood(msg: DetectionFrame, key: str) -> None:
            flood_count[0] += 1

        node.subscribe(FLOOD, DetectionFrame, on_flood, depth=100_000)
        stop = threading.Event()
        reporter = threading.Thread(target=_report_floods, args=(done_pub.put, flood_count, duration, stop))
        reporter.start()
        while reporter.is_alive():
            node.spin_once(0.01)
        stop.set()


def _report_floods(put, counter, duration, stop=None) -> None:
    t_end = time.monotonic() + duration
    while time.monotonic() < t_end:
        time.sleep(0.05)
        put(json.dumps({"floods": counter[0], "cpu": time.process_time()}).encode())


# ------------------------------------------------------------------ measuring side
def measure(mode: str, endpoint: str, pings: int, flood_seconds: float) -> dict:
    echo_duration = pings * 0.01 + flood_seconds + 30
    echo = subprocess.Popen([sys.executable, __file__, "--echo", mode, "--endpoint", endpoint,
                             "--duration", str(echo_duration)])
    try:
        with open_session(client_settings(endpoint)) as s:
            latest = {"floods": 0, "cpu": 0.0}
            s.declare_subscriber(DONE, lambda sample: latest.update(json.loads(sample.payload.to_bytes())))
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline and not _echo_ready(s):
                time.sleep(0.1)
            # ---- latency
            lat: list[float] = []
            got = threading.Event()
            sent_at = [0.0]

            if mode in ("bare", "msgpack"):
                payload = frame(0).encode()
                as_dict = msgpack.unpackb(payload)
                ping = s.declare_publisher(PING)

                def on_pong(sample):
                    if mode == "msgpack":
                        msgpack.unpackb(sample.payload.to_bytes())
                    lat.append((time.perf_counter() - sent_at[0]) / 2)
                    got.set()

                s.declare_subscriber(PONG, on_pong)
                if mode == "bare":
                    send = lambda i: ping.put(payload)  # noqa: E731
                else:
                    send = lambda i: ping.put(msgpack.packb(dict(as_dict, seq=i)))  # noqa: E731
                node = None
            else:
                node = Node("pinger", keys=KEYS, session=s)
                node.__enter__()
                ping_pub = node.publisher(PING, DetectionFrame)

                def on_pong_msg(msg, key):
                    lat.append((time.perf_counter() - sent_at[0]) / 2)
                    got.set()

                node.subscribe(PONG, DetectionFrame, on_pong_msg)
                spinner_stop = threading.Event()

                def spin():
                    while not spinner_stop.is_set():
                        node.spin_once(0.01)

                spinner = threading.Thread(target=spin, daemon=True)
                spinner.start()
                send = lambda i: ping_pub.put(frame(i))  # noqa: E731
            for i in range(pings + 50):
                got.clear()
                sent_at[0] = time.perf_counter()
                send(i)
                if not got.wait(2.0):
                    raise RuntimeError("echo did not answer")
                time.sleep(0.001)
            lat = lat[50:]  # warm-up
            # ---- throughput
            base, base_cpu = latest["floods"], latest["cpu"]
            flood_pub = s.declare_publisher(FLOOD, congestion_control=zenoh.CongestionControl.BLOCK)
            payload = frame(1).encode()
            as_dict = msgpack.unpackb(payload)
            t0 = time.perf_counter()
            sent = 0
            while time.perf_counter() - t0 < flood_seconds:
                if mode == "bare":
                    flood_pub.put(payload)
                elif mode == "msgpack":
                    flood_pub.put(msgpack.packb(dict(as_dict, seq=sent)))
                else:
                    flood_pub.put(frame(sent).encode())  # the runtime path encodes every message
                sent += 1
            send_time = time.perf_counter() - t0
            # wait for the receiver to drain
            last, stable_since = -1, time.monotonic()
            while time.monotonic() - stable_since < 1.0:
                time.sleep(0.1)
                if latest["floods"] != last:
                    last, stable_since = latest["floods"], time.monotonic()
            received = latest["floods"] - base
            cpu = latest["cpu"] - base_cpu
            elapsed = time.perf_counter() - t0 - 1.0
            if node is not None:
                spinner_stop.set()
                spinner.join()
                node.__exit__(None, None, None)
    finally:
        echo.terminate()
        echo.wait(10)
    lat_us = sorted(x * 1e6 for x in lat)
    return {
        "p50_us": statistics.median(lat_us),
        "p99_us": lat_us[int(0.99 * (len(lat_us) - 1))],
        "sent": sent,
        "received": received,
        "msgs_per_s": received / max(elapsed, send_time),
        "cpu_us_per_msg": cpu / max(received, 1) * 1e6,
        "payload_bytes": len(frame(0).encode()),
    }


def _echo_ready(s: zenoh.Session) -> bool:
    replies = list(s.liveliness().get(f"{KEYS.prefix}/**", timeout=0.3))
    return bool(replies) or _probe_subscriber(s)


def _probe_subscriber(s: zenoh.Session) -> bool:
    pub = s.declare_publisher(PING)
    status = pub.matching_status.matching
    pub.undeclare()
    return status


def main(quick: bool, modes: tuple[str, ...] = MODES) -> dict:
    port = free_port()
    endpoint = tcp_endpoint(port)
    router = subprocess.Popen([sys.executable, "-m", "protege.runtime.router", "--listen", endpoint],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not wait_for_port(LOOPBACK, port, 10):
            raise RuntimeError("router did not start")
        pings, flood = (300, 1.5) if quick else (2000, 4.0)
        results = {mode: measure(mode, endpoint, pings, flood) for mode in modes}
    finally:
        router.terminate()
        router.wait(10)
    if set(modes) != set(MODES):  # a partial run (while working on one path): its figures, no ratios
        for mode, r in results.items():
            print(f"{mode}: p50 {r['p50_us']:.1f} µs, p99 {r['p99_us']:.1f} µs, {r['msgs_per_s']:.0f} msgs/s, "
                  f"lost {r['sent'] - r['received']}, rx CPU {r['cpu_us_per_msg']:.1f} µs/msg")
        return results
    bare, rt = results["bare"], results["runtime"]
    mp = results["msgpack"]
    ratios = {
        "latency_p50_ratio": rt["p50_us"] / bare["p50_us"],
        "latency_p99_ratio": rt["p99_us"] / bare["p99_us"],
        "throughput_ratio": bare["msgs_per_s"] / rt["msgs_per_s"],
        "vs_msgpack_latency_p50_ratio": rt["p50_us"] / mp["p50_us"],
        "vs_msgpack_throughput_ratio": mp["msgs_per_s"] / rt["msgs_per_s"],
    }
    print(f"payload {bare['payload_bytes']} B (DetectionFrame, 5 robots + ball), 2 processes via a loopback router")
    print(f"{'path':10s} {'p50 µs':>9s} {'p99 µs':>9s} {'msgs/s':>10s} {'lost':>6s} {'rx CPU µs/msg':>14s}")
    for mode in MODES:
        r = results[mode]
        print(f"{mode:10s} {r['p50_us']:9.1f} {r['p99_us']:9.1f} {r['msgs_per_s']:10.0f} {r['sent'] - r['received']:6d} "
              f"{r['cpu_us_per_msg']:14.1f}")
    print(f"runtime/bare: latency p50 x{ratios['latency_p50_ratio']:.2f} (goal <= 1.2), "
          f"p99 x{ratios['latency_p99_ratio']:.2f}, throughput 1/{ratios['throughput_ratio']:.1f} (goal >= 1/5)")
    print(f"runtime/msgpack: latency p50 x{ratios['vs_msgpack_latency_p50_ratio']:.2f}, "
          f"throughput cost x{ratios['vs_msgpack_throughput_ratio']:.2f}")
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores: above ~1 the figures are the machine's)")
    out = {"bench": "runtime", "quick": quick, "load": load[0], **{f"{m}_{k}": v for m, r in results.items() for k, v in r.items()},
           **ratios}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--modes", default=",".join(MODES), help="paths to measure (default: all, with the ratios)")
    parser.add_argument("--echo", choices=MODES, help=argparse.SUPPRESS)
    parser.add_argument("--endpoint", help=argparse.SUPPRESS)
    parser.add_argument("--duration", type=float, default=60, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        run_echo(args.echo, args.endpoint, args.duration)
    else:
        main(args.quick, tuple(m for m in args.modes.split(",") if m))
