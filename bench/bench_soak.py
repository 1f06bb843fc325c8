"""Soak: a launched 5-robot team in lockstep for minutes; memory of every node, messages, drops, crashes.

What it answers: does anything grow without bound (a queue, a cache, a log
buffer) or crash when a whole team runs for a long time? It launches the team
(`protege launch`, its own process, so this process forks nothing after it
opens zenoh), lets it warm up, samples every node's resident memory (VmRSS
from /proc) at the end of the warm-up and at the end, and reads every node's
heartbeat counters over zenoh: messages sent, malformed samples dropped,
out-of-bounds samples rejected (runtime/bounds.py, the clock), observations the
world view ignored (low confidence, out of order), queue overflows, handler errors. The goal of
issue #11: RSS growth <= 10 % after warm-up, zero crashes.

The team: the five demonstrators of deploy/teams/soccer.toml (no imitator: it
would first learn its self-model for minutes), episodes until stopped.

    nice python bench/bench_soak.py [--duration 600] [--warmup 60] [--quick]

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

ROOT = Path(__file__).resolve().parents[1]
SOCCER = ROOT / "deploy" / "teams" / "soccer.toml"
GOAL_GROWTH = 0.10  # the goal: RSS growth after warm-up at most 10 %


@dataclass
class NodeRow:
    name: str
    pid: int
    rss_start: int = 0  # kB, at the end of the warm-up
    rss_end: int = 0
    counters: dict[str, int] = field(default_factory=dict)

    def total(self, prefix: str) -> int:
        return sum(v for k, v in self.counters.items() if k.startswith(prefix))


def team_file(out: Path, source: Path = SOCCER) -> Path:
    """The soak team: soccer.toml's demonstrators only, on a free port, episodes until stopped."""
    data = tomllib.loads(source.read_text())
    robots = {rid: r for rid, r in data["robots"].items() if r.get("role", "demonstrator") != "imitator"}
    lines = ['team = "soak"', "", "[zenoh]", 'router = "embedded"', "port = 0", "", "[clock]", 'mode = "lockstep"',
             f"dt = {data.get('clock', {}).get('dt', 1 / 30)}", "", "[episodes]", "count = 0", "time_limit = 60.0",
             "seed = 1", "", "[sim]", f"episode_robots = {json.dumps(list(robots))}", ""]
    for cam, table in data.get("camera", {}).items():
        lines.append(f"[camera.{cam}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in table.items()]
        lines.append("")
    for rid, r in robots.items():
        lines.append(f"[robots.{rid}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in r.items()]
        lines.append("")
    path = out / "soak.toml"
    path.write_text("\n".join(lines))
    return path


def rss_kb(pid: int) -> int:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


class Watch:
    """Reads the launcher's output: which node runs under which pid, and every failure."""

    STARTED = re.compile(r"^\[launcher\] (?:re)?started (\S+) \(pid (\d+)\)")

    def __init__(self, proc: subprocess.Popen, log_path: Path) -> None:
        self.pids: dict[str, int] = {}
        self.failures: list[str] = []
        self.endpoint = ""
        self.lines = 0
        self._proc = proc
        self._log = open(log_path, "w")
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        assert self._proc.stdout is not None
        for line in self._proc.stdout:
            self._log.write(line)
            self.lines += 1
            if m := self.STARTED.match(line):
                self.pids[m.group(1)] = int(m.group(2))
            elif line.startswith("[launcher]") and (" failed:" in line or " is hung" in line):
                self.failures.append(line.strip())
            elif line.startswith("[launcher] team ") and "router " in line:
                self.endpoint = line.split("router ", 1)[1].split(",", 1)[0]
        self._log.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=600.0, help="s of the soak after warm-up (default 600)")
    parser.add_argument("--warmup", type=float, default=60.0, help="s before the first memory sample")
    parser.add_argument("--quick", action="store_true", help="60 s after a 20 s warm-up (make bench)")
    parser.add_argument("--team", type=Path, help="a team file instead of soccer.toml's demonstrators")
    parser.add_argument("--run-dir", type=Path, help="where the team's logs go (default: a temp directory)")
    args = parser.parse_args(argv)
    if args.quick:
        args.duration, args.warmup = 60.0, 20.0
    work = Path(tempfile.mkdtemp(prefix="protege-soak-"))
    team = args.team or team_file(work)
    run_dir = args.run_dir or work / "run"
    cmd = [sys.executable, "-m", "protege.console.cli", "launch", str(team), "--run-dir", str(run_dir)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"))
    watch = Watch(proc, work / "launcher.log")
    status: dict[str, dict[str, int]] = {}
    lock = threading.Lock()
    try:
        deadline = time.monotonic() + 60
        while not watch.endpoint and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        if not watch.endpoint:
            print(f"the team did not start; see {work / 'launcher.log'}", file=sys.stderr)
            return 1
        from protege.runtime.messages import DecodeError, NodeStatus
        from protege.runtime.zconfig import client_settings, open_session

        def on_status(sample: zenoh.Sample) -> None:
            try:
                st = NodeStatus.decode(sample.payload.to_bytes())
            except DecodeError:
                return
            with lock:
                status[st.node] = dict(st.counters)

        with open_session(client_settings(watch.endpoint)) as session:
            sub = session.declare_subscriber("protege/soak/status/*", on_status)
            time.sleep(args.warmup)  # a bench measures over wall time: the warm-up is a duration, not a condition
            rows = {name: NodeRow(name, pid, rss_start=rss_kb(pid)) for name, pid in watch.pids.items()}
            t0 = time.monotonic()
            time.sleep(args.duration)
            soaked = time.monotonic() - t0
            for name, row in rows.items():
                pid = watch.pids.get(name, row.pid)
                row.rss_end = rss_kb(pid) if pid == row.pid else 0  # restarted: its memory is another process'
                with lock:
                    row.counters = dict(status.get(name, {}))
            sub.undeclare()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
    ticks = rows["sim"].total("sent/protege/soak/clock") if "sim" in rows else 0
    print(f"soak: {len(rows)} nodes, {soaked:.0f} s after a {args.warmup:.0f} s warm-up, "
          f"{ticks} clock ticks sent ({ticks / max(soaked + args.warmup, 1):.1f}/s overall)")
    print(f"{'node':14s} {'RSS start MB':>12s} {'RSS end MB':>10s} {'growth':>7s} {'sent':>9s} {'dropped':>7s} "
          f"{'rejected':>8s} {'ignored':>7s} {'overflow':>8s} {'errors':>6s}")
    growths = []
    for row in rows.values():
        growth = (row.rss_end - row.rss_start) / row.rss_start if row.rss_start and row.rss_end else float("nan")
        if row.rss_start and row.rss_end:
            growths.append(growth)
        print(f"{row.name:14s} {row.rss_start / 1024:12.1f} {row.rss_end / 1024:10.1f} {100 * growth:6.1f}% "
              f"{row.total('sent/'):9d} {row.total('dropped/'):7d} {row.total('rejected/protege/'):8d} "
              f"{row.total('filtered/worldview/'):7d} {row.total('overflow/'):8d} {row.total('handler_errors/'):6d}")
    crashes = len(watch.failures)
    worst = max(growths) if growths else float("nan")
    ok = crashes == 0 and growths and worst <= GOAL_GROWTH
    print(f"crashes/hangs: {crashes}; worst RSS growth {100 * worst:.1f}% (goal <= {100 * GOAL_GROWTH:.0f}%, "
          f"0 crashes): {'met' if ok else 'NOT met'}")
    for line in watch.failures:
        print(f"  {line}")
    print(json.dumps({
        "bench": "soak", "seconds": round(soaked, 1), "warmup": args.warmup, "ticks": ticks, "crashes": crashes,
        "worst_rss_growth": round(worst, 4), "goal_met": bool(ok),
        "nodes": {r.name: {"rss_start_kb": r.rss_start, "rss_end_kb": r.rss_end, "sent": r.total("sent/"),
                           "dropped": r.total("dropped/"), "rejected": r.total("rejected/protege/"),
                           "ignored_by_view": r.total("filtered/worldview/"),
                           "overflow": r.total("overflow/"), "handler_errors": r.total("handler_errors/")}
                  for r in rows.values()},
    }))
    return 0 if crashes == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
