"""The launched team's tick: real-time factor, CPU per process, and the critical path per hop.

It launches the default team (deploy/teams/soccer.toml: sim, vision, five
demonstrators, the imitator) in lockstep under vision through ``protege launch``
on a free loopback port, plays a few seeded episodes, and reads the timestamps
every node writes for each tick when ``$PROTEGE_TRACE_DIR`` is set
(runtime/trace.py: CLOCK_MONOTONIC, one clock for every process of the host).
This process opens no zenoh: it adds no traffic to the links it measures.

Per tick k, the hops (ms, p50/p99 over the ticks):

- sim: physics and referee (``begin`` -> ``step``), render and encode (-> ``render``),
  the frame's put (-> ``frame``), truth and the clock's put (-> ``clock``);
- frame transport and decode (sim ``frame`` -> vision ``frame_in``), detection (-> ``detected``),
  the detections' puts (-> ``published``), vision's ack;
- per lockstep member: the clock reaching it (``clock`` -> ``tick_in``), its handling until its ack,
  the detections reaching it (vision ``published`` -> ``det_in``), the ack reaching the sim (-> ``ack_in``);
- the sim's wake after the last ack (-> ``begin`` of k+1).

The critical path of a tick runs through its last acker: the sim's part, then that member's chain (for vision
and the imitator, the frame's way through vision; for a robot, the clock's way to it), then the ack's way back.
Its hops' means add up to the mean tick. Beside it, the in-process runner (sim/runner.py: the same SimConfig,
the same brains built from the same node configs, rendered frames through the same vision pipeline) on the
same episodes gives the reference real-time factor.

    nice -n 10 .venv/bin/python bench/bench_team.py [--episodes 5] [--time-limit 20] [--seed 1]
        [--quick] [--no-reference] [--set PATH=VALUE ...]

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

ROOT = Path(__file__).resolve().parents[1]
TEAM = ROOT / "deploy" / "teams" / "soccer.toml"
MODEL = ROOT / "runs" / "self-model.npz"  # the launcher learns it in-process first when it is missing
#: The issue's goals (#20): at least 5x real time, within 1.2x of the in-process runner's.
GOAL_RTF = 5.0
GOAL_VS_IN_PROCESS = 1.2
Rows = Sequence[tuple[str, int, int]]  # (event, key, monotonic ns), as runtime/trace.py writes them


# ------------------------------------------------------------------ aggregation (pure: tested on synthetic traces)
def _index(rows: Rows) -> dict[str, dict[int, int]]:
    """event -> key -> ns of its first occurrence (a re-sent tick's second ack is not a hop)."""
    out: dict[str, dict[int, int]] = {}
    for event, key, ns in rows:
        out.setdefault(event, {}).setdefault(key, ns)
    return out


def _frames_by_tick(index: dict[str, dict[int, int]], dt: float) -> dict[str, dict[int, int]]:
    """A vision-side index keyed by capture time in ms (``*_ms`` events) re-keyed by tick."""
    out: dict[str, dict[int, int]] = {}
    for event, by_ms in index.items():
        if event.endswith("_ms"):
            out[event[:-3]] = {round(ms / 1000.0 / dt): ns for ms, ns in by_ms.items()}
    return out


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) by linear interpolation; NaN for no values."""
    if not values:
        return math.nan
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


def analyse(traces: Mapping[str, Rows], dt: float, sim: str = "sim", vision: str = "vision-main",
            skip: int = 30) -> dict[str, Any]:
    """Hops per tick, their p50/p99, the critical path and the real-time factor, from every node's trace.

    `skip` ticks at the start are left out of the hops (the first episode's start-up: imitator and vision
    warming). Ticks where a hop's timestamps are missing (a frame dropped, a member dropped) lack that hop.
    """
    s = _index(traces.get(sim, ()))
    members = sorted(n for n, rows in traces.items() if n != sim and any(e == "ack" for e, _, _ in rows))
    idx = {n: _index(traces[n]) for n in members}
    frames = {n: _frames_by_tick(idx[n], dt) for n in members}
    begin, step, render, frame, clock = (s.get(e, {}) for e in ("begin", "step", "render", "frame", "clock"))
    ticks = sorted(k for k in clock if k + 1 in begin and k in begin and k >= skip)
    hops: dict[str, list[float]] = {}
    path: dict[str, list[float]] = {}
    last_acker: dict[str, int] = {}
    tick_ms: list[float] = []

    def hop(name: str, a: int | None, b: int | None, store: dict[str, list[float]] | None = None) -> float | None:
        if a is None or b is None:
            return None
        ms = (b - a) / 1e6
        (hops if store is None else store).setdefault(name, []).append(ms)
        return ms

    for k in ticks:
        tick_ms.append((begin[k + 1] - begin[k]) / 1e6)
        hop("sim: physics + referee", begin[k], step.get(k))
        hop("sim: render + encode", step.get(k), render.get(k))
        hop("sim: frame put", render.get(k), frame.get(k))
        hop("sim: truth + clock put", frame.get(k), clock[k])
        acks_in: dict[str, int] = {}
        for m in members:
            got = s.get(f"ack_in/{m}", {}).get(k)
            if got is not None:
                acks_in[m] = got
            f = frames[m]
            if "frame_in" in f:  # the vision server
                hop(f"{m}: frame transport + decode", frame.get(k), f["frame_in"].get(k))
                hop(f"{m}: detect", f["frame_in"].get(k), f.get("detected", {}).get(k))
                hop(f"{m}: detections put", f.get("detected", {}).get(k), f.get("published", {}).get(k))
            if "det_in" in f and vision in frames:
                hop(f"{m}: detections transport", frames[vision].get("published", {}).get(k), f["det_in"].get(k))
            hop(f"{m}: clock transport", clock[k], idx[m].get("tick_in", {}).get(k))
            hop(f"{m}: handling to ack", idx[m].get("tick_in", {}).get(k), idx[m].get("ack", {}).get(k))
            hop(f"{m}: ack transport", idx[m].get("ack", {}).get(k), got)
        if not acks_in:
            continue
        last = max(acks_in, key=acks_in.__getitem__)
        last_acker[last] = last_acker.get(last, 0) + 1
        hop("sim: wake after the last ack", acks_in[last], begin[k + 1])
        # the critical path: the sim's part, the last acker's chain, the ack back, the wake
        chain = _chain(last, k, s, idx[last], frames[last], frames.get(vision, {}), clock[k], frame.get(k))
        points = [("begin", begin[k])] + chain + [("ack transport", acks_in[last]), ("sim wakes", begin[k + 1])]
        for (_, a), (name, b) in zip(points, points[1:]):
            path.setdefault(name, []).append(max(0, b - a) / 1e6)
    first, final = min(clock, default=0), max(clock, default=0)
    wall = (clock[final] - clock[first]) / 1e9 if final > first else math.nan
    n = sum(last_acker.values())
    return {
        "ticks": len(tick_ms),
        "rtf": (final - first) * dt / wall if wall and wall > 0 else math.nan,
        "sim_seconds": (final - first) * dt, "wall_seconds": wall,
        "tick_ms": _stats(tick_ms),
        "hops": {name: _stats(v) for name, v in hops.items()},
        "last_acker": {m: c / n for m, c in sorted(last_acker.items(), key=lambda kv: -kv[1])} if n else {},
        "critical_path_ms": {name: sum(v) / max(n, 1) for name, v in path.items()},
    }


def _chain(member: str, k: int, sim: dict[str, dict[int, int]], own: dict[str, dict[int, int]],
           own_frames: dict[str, dict[int, int]], vision_frames: dict[str, dict[int, int]], clock: int,
           frame: int | None) -> list[tuple[str, int]]:
    """The timestamps a member's ack of tick `k` waited on, in order, named generically (so that the means over
    ticks with different last ackers add up): a member that waits for the tick's frame (the vision server, one
    that holds its ticks: the imitator) waited on the frame's way through vision; any other on the clock's."""
    s = [("sim step", sim.get("step", {}).get(k)), ("sim render + encode", sim.get("render", {}).get(k)),
         ("sim frame put", frame)]
    if "frame_in" in own_frames:  # the vision server itself
        s += [("frame transport + decode", own_frames["frame_in"].get(k)),
              ("vision detect", own_frames.get("detected", {}).get(k)),
              ("detections put", own_frames.get("published", {}).get(k))]
    elif "hold" in own:  # waits for the tick's frame: the detections' way to it
        s += [("frame transport + decode", vision_frames.get("frame_in", {}).get(k)),
              ("vision detect", vision_frames.get("detected", {}).get(k)),
              ("detections put", vision_frames.get("published", {}).get(k)),
              ("detections transport", own_frames.get("det_in", {}).get(k)),
              ("member handles detections", own_frames.get("det_done", {}).get(k))]
    else:
        s += [("sim truth + clock put", clock), ("clock transport", own.get("tick_in", {}).get(k))]
    s.append(("member acks", own.get("ack", {}).get(k)))
    out: list[tuple[str, int]] = []
    last = None
    for name, ns in s:
        if ns is None:
            continue
        if last is not None and ns < last:
            ns = last  # happened before the previous step was done: it waited on that one, not on this
        out.append((name, ns))
        last = ns
    return out


def _stats(values: Sequence[float]) -> dict[str, float]:
    return {"p50": percentile(values, 50), "p99": percentile(values, 99),
            "mean": sum(values) / len(values) if values else math.nan, "n": len(values)}


def cpu_shares(samples: Mapping[int, Sequence[tuple[float, float]]], names: Mapping[int, str], t0: float,
               t1: float) -> dict[str, float]:
    """Per process name: CPU seconds spent between wall times t0 and t1 (monotonic s) over (t1 - t0), as a
    fraction of one core, from each pid's (time, cpu seconds) samples (the nearest sample at each end)."""
    out: dict[str, float] = {}
    for pid, series in samples.items():
        inside = [(t, c) for t, c in series if t0 - 1.0 <= t <= t1 + 1.0]
        if len(inside) < 2:
            continue
        (ta, ca), (tb, cb) = inside[0], inside[-1]
        if tb > ta:
            name = names.get(pid, str(pid))
            out[name] = out.get(name, 0.0) + (cb - ca) / (tb - ta)
    return out


# ------------------------------------------------------------------ the launched team
def _cpu_seconds(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _descendants(root: int) -> dict[int, str]:
    """Every live process under `root` (and root), with its command line."""
    parents: dict[int, int] = {}
    cmds: dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmds[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, IndexError, ValueError):
            continue
        parents[int(entry.name)] = ppid
    out = {root: cmds.get(root, "")}
    grew = True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in out and pid not in out:
                out[pid] = cmds.get(pid, "")
                grew = True
    return out


def launch(episodes: int, time_limit: float, seed: int, overrides: Sequence[str], work: Path,
           team: Path = TEAM) -> dict[str, Any]:
    """Run the team once with tracing on; its traces, CPU samples, names of the pids, summary and wall time."""
    trace_dir, run_dir = work / "trace", work / "run"
    sets = [f"episodes.count={episodes}", f"episodes.time_limit={time_limit}", f"episodes.seed={seed}",
            "zenoh.port=0", f"imitator.model_path={MODEL}", *overrides]
    cmd = [sys.executable, "-m", "protege.console.cli", "launch", str(team), "--run-dir", str(run_dir)]
    for item in sets:
        cmd += ["--set", item]
    env = dict(os.environ, PYTHONUNBUFFERED="1", PROTEGE_TRACE_DIR=str(trace_dir))
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, bufsize=1, env=env,
                            cwd=work)
    names: dict[int, str] = {proc.pid: "launcher"}
    lines: list[str] = []

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("[launcher] started ") and "(pid " in line:
                name = line.split()[2]
                names[int(line.split("(pid ", 1)[1].split(")", 1)[0])] = name

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    samples: dict[int, list[tuple[float, float]]] = {}
    while proc.poll() is None:  # sample every process of the team's CPU while it runs
        now = time.monotonic()
        for pid, cmdline in _descendants(proc.pid).items():
            cpu = _cpu_seconds(pid)
            if cpu is not None:
                samples.setdefault(pid, []).append((now, cpu))
                if pid not in names and "protege.runtime.router" in cmdline:
                    names[pid] = "router"
        time.sleep(0.25)
    reader.join(5)
    wall = time.monotonic() - t0
    from protege.runtime.trace import read_trace

    traces = {p.stem: read_trace(p) for p in sorted(trace_dir.glob("*.trace"))}
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    if proc.returncode != 0:
        sys.stderr.write("".join(lines[-30:]))
        raise RuntimeError(f"the launch failed (exit {proc.returncode}); its output: {work / 'launch.log'}")
    (work / "launch.log").write_text("".join(lines))
    return {"traces": traces, "samples": samples, "names": names, "summary": summary, "wall": wall}


# ------------------------------------------------------------------ the in-process reference
def in_process(episodes: int, time_limit: float, seed: int, overrides: Sequence[str],
               team_file: Path = TEAM) -> dict[str, Any]:
    """The same episodes through the in-process runner (vision on), with the brains the nodes would build."""
    from protege.agents.demonstrators.skills import make_skill
    from protege.agents.imitator.brain import ImitatorBrain
    from protege.agents.imitator.node import ImitatorConfig, load_model
    from protege.agents.robot_node import RobotBrain, RobotConfig
    from protege.agents.worldview import WorldView
    from protege.console.team import load_team
    from protege.hardware.profiles import profile
    from protege.sim.config import SimConfig
    from protege.sim.runner import RunnerParams, run_episodes

    team = load_team(team_file, [f"episodes.count={episodes}", f"episodes.time_limit={time_limit}",
                                 f"episodes.seed={seed}", f"imitator.model_path={MODEL}", *overrides])
    agents: dict[str, Any] = {}
    sim_config = None
    for spec in team.node_specs():
        if spec.kind == "sim":
            sim_config = SimConfig.from_dict(json.loads(json.dumps(spec.config)))
        elif spec.kind == "robot":
            c = RobotConfig.from_dict(spec.config)
            agents[c.robot] = RobotBrain(c.robot, profile(c.body), make_skill(c.skill, c.skill_params),
                                         c.node_params, seed=c.seed, view=WorldView(field_spec=c.field))
        elif spec.kind == "imitator":
            c = ImitatorConfig.from_dict(spec.config)
            agents[c.robot] = ImitatorBrain(c.robot, profile(c.body), c.imitator, demonstrators=c.demonstrators,
                                            recognizer=load_model(c), frame_period=c.clock.dt, field_spec=c.field)
    assert sim_config is not None
    result = run_episodes(sim_config, agents, RunnerParams(vision=True, seed=seed))
    return {"rtf": result.frames * sim_config.clock.dt / result.wall_seconds, "wall_seconds": result.wall_seconds,
            "frames": result.frames,
            "episodes": [{"robot": e.robot, "outcome": e.outcome, "time_s": round(e.episode_t, 3)}
                         for e in result.episodes]}


# ------------------------------------------------------------------ report
def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"{one:.2f} {five:.2f} {fifteen:.2f}"


def report(result: dict[str, Any], cpu: dict[str, float], reference: dict[str, Any] | None,
           episodes: Iterable[Mapping[str, Any]]) -> None:
    """The figures as tables a person reads."""
    print(f"launched team: {result['ticks']} ticks measured, real-time factor {result['rtf']:.2f}x "
          f"({result['sim_seconds']:.1f} s of sim time in {result['wall_seconds']:.1f} s)")
    t = result["tick_ms"]
    print(f"tick: p50 {t['p50']:.2f} ms, p99 {t['p99']:.2f} ms, mean {t['mean']:.2f} ms (real time: 33.33 ms)")
    print(f"\n{'hop':44s} {'p50 ms':>8s} {'p99 ms':>8s} {'mean ms':>8s}")
    for name, h in sorted(result["hops"].items()):
        print(f"{name:44s} {h['p50']:8.2f} {h['p99']:8.2f} {h['mean']:8.2f}")
    print("\ncritical path (mean ms per tick, through the last acker; adds up to the mean tick):")
    for name, ms in result["critical_path_ms"].items():
        print(f"  {name:40s} {ms:7.2f}")
    print("last acker: " + ", ".join(f"{m} {100 * share:.0f}%" for m, share in result["last_acker"].items()))
    print("\nCPU, % of one core over the measured ticks: " +
          ", ".join(f"{n} {100 * c:.0f}" for n, c in sorted(cpu.items(), key=lambda kv: -kv[1])) +
          f"; total {sum(cpu.values()):.2f} cores")
    print("episodes (launched): " + ", ".join(f"{e['robot']} {e['outcome']} {e['time_s']}" for e in episodes))
    if reference is not None:
        print(f"in-process runner on the same episodes: {reference['rtf']:.2f}x real time "
              f"({reference['frames']} frames in {reference['wall_seconds']:.1f} s); episodes: " +
              ", ".join(f"{e['robot']} {e['outcome']} {e['time_s']}" for e in reference["episodes"]))
        ratio = reference["rtf"] / result["rtf"]
        print(f"goals: launched >= {GOAL_RTF:g}x: {'met' if result['rtf'] >= GOAL_RTF else 'missed'}; "
              f"in-process / launched = {ratio:.2f} (goal <= {GOAL_VS_IN_PROCESS}): "
              f"{'met' if ratio <= GOAL_VS_IN_PROCESS else 'missed'}")
    print(f"load average {_load()} (2 cores: above ~1 the figures are the machine's)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=5, help="episodes (default 5: each demonstrator once)")
    ap.add_argument("--time-limit", type=float, default=20.0, help="s of sim time per episode (default 20)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="2 episodes of 10 s")
    ap.add_argument("--no-reference", action="store_true", help="skip the in-process runner")
    ap.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", help="team-file override")
    ap.add_argument("--keep", type=Path, help="keep the run (traces, logs) in this folder")
    a = ap.parse_args(argv)
    if a.quick:
        a.episodes, a.time_limit = 2, 10.0
    work = a.keep or Path(tempfile.mkdtemp(prefix="protege-bench-team-"))
    work.mkdir(parents=True, exist_ok=True)
    from protege.console.team import load_team

    dt = load_team(TEAM, a.set).clock.dt
    run = launch(a.episodes, a.time_limit, a.seed, a.set, work)
    result = analyse(run["traces"], dt)
    clock = run["traces"].get("sim", [])
    ticks = [ns for e, _, ns in clock if e == "clock"]
    cpu = cpu_shares(run["samples"], run["names"], min(ticks) / 1e9, max(ticks) / 1e9) if ticks else {}
    episodes = run["summary"].get("episodes", [])
    reference = None if a.no_reference else in_process(a.episodes, a.time_limit, a.seed, a.set)
    report(result, cpu, reference, episodes)
    out = {"bench": "team", "episodes": a.episodes, "time_limit": a.time_limit, "seed": a.seed, "sets": a.set,
           "load": os.getloadavg()[0], "rtf": result["rtf"], "tick_ms": result["tick_ms"], "hops": result["hops"],
           "critical_path_ms": result["critical_path_ms"], "last_acker": result["last_acker"], "cpu": cpu,
           "launch_wall_s": run["wall"], "launched_episodes": episodes,
           "in_process_rtf": reference["rtf"] if reference else None,
           "in_process_episodes": reference["episodes"] if reference else None}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
