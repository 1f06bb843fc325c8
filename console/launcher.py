"""The launcher: one command starts a whole team, each node its own process.

``protege launch deploy/teams/soccer.toml`` starts the embedded zenoh router
(a child process on ``tcp/127.0.0.1:<port>``), then the sim, the vision
server(s) and every robot, each as ``python -m <module> --config <file>``. It
prefixes and files each node's output, restarts a node per its policy, stops
everything on Ctrl-C/SIGTERM (SIGTERM, then SIGKILL after a grace period) and
exits non-zero when a required node fails for good. The launcher never opens
zenoh itself: every process it spawns is fresh, never a fork of a zenoh
process.
"""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Mapping

from ..runtime.bounds import FIELD_ENV, field_env
from ..runtime.modelfile import write_atomically
from ..runtime.node import (CONFIG_ERROR_EXIT, HEARTBEAT_DIR_ENV, PARENT_ENV, SIM_JOURNAL, STACK_DUMP_SIGNAL,
                            STATE_DIR_ENV)
from .team import NodeSpec, RestartPolicy, Team
from ..runtime.zconfig import (CONFIG_ENV, ENDPOINT_FILE, LATEST_RUN, LOOPBACK, ROUTER_ENV, RUN_ENV, TEAM_ENV,
                               TEAM_FILE, free_port, tcp_endpoint, wait_for_port)

#: Seconds a stopping node gets between SIGTERM and SIGKILL.
GRACE_PERIOD = 3.0
#: Seconds a node to be killed gets to write its threads' stacks to its log (STACK_DUMP_SIGNAL) first.
STACK_DUMP_WAIT = 0.5
#: Seconds to wait for the embedded router to accept connections.
ROUTER_READY_TIMEOUT = 10.0
#: First restart delay; doubles with each restart of the same node.
RESTART_BACKOFF = 0.5
#: What a launch leaves at its end, in the run directory (see :func:`write_summary`).
SUMMARY_NAME = "summary.json"
SUMMARY_FORMAT = "protege-launch-summary"
SUMMARY_VERSION = 1
#: The journal's outcome events (sim/referee.py OUTCOMES), and how the summary counts them per robot.
OUTCOMES = {"goal": "goals", "own_goal": "own_goals", "timeout": "timeouts"}


class LaunchError(RuntimeError):
    """The team could not be started."""


@dataclass
class _Child:
    spec: NodeSpec
    log_path: Path
    process: subprocess.Popen | None = None
    restarts: int = 0  # since the node was last stable (policy.stable_period): what max_restarts limits
    total_restarts: int = 0
    started_at: float = 0.0
    started_wall: float = 0.0
    next_start: float | None = None  # pending restart time
    done: bool = False  # exited for good (cleanly, or failed past its policy)
    hung: bool = False  # killed by the launcher for a stopped heartbeat
    reader: threading.Thread | None = None
    end_state: str = ""  # how it ended, for the summary: finished | failed | stopped | killed | exited
    exit_code: int | None = None
    stop_s: float | None = None  # seconds from the launcher's SIGTERM to the process's end


@dataclass
class LaunchResult:
    exit_code: int
    reason: str
    run_dir: Path
    restarts: dict[str, int] = field(default_factory=dict)
    summary: Path | None = None  # runs/<run>/summary.json (write_summary)


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def select_specs(specs: list[NodeSpec], only: list[str] | None = None, exclude: list[str] | None = None
                 ) -> list[NodeSpec]:
    """The part of a team one launcher runs (``--only`` / ``--except``: e.g. the field PC runs sim and vision,
    each robot's computer its robot). Unknown names are a :class:`LaunchError` naming the team's nodes."""
    names = [s.name for s in specs]
    for name in list(only or []) + list(exclude or []):
        if name not in names:
            raise LaunchError(f"{name!r} is not a node of this team (nodes: {', '.join(names)})")
    chosen = [s for s in specs if (not only or s.name in only) and s.name not in (exclude or [])]
    if not chosen:
        raise LaunchError("--only/--except leave no node to start")
    return chosen


def read_journal(path: Path) -> list[dict[str, Any]]:
    """The sim's journal records (header left out), read without importing sim/: [] for a missing file.

    Tolerant on purpose: the summary is written while a sim may have been killed mid-line, and a summary
    with one episode missing beats none; a file of another format gives []."""
    try:
        lines = path.read_bytes().split(b"\n")
    except OSError:
        return []
    records: list[dict[str, Any]] = []
    for i, line in enumerate(lines):
        try:
            record = json.loads(line)
        except ValueError:
            continue  # a blank or torn line
        if i == 0:
            if not isinstance(record, dict) or record.get("format") != "protege-sim-journal":
                return []
            continue
        if isinstance(record, dict) and isinstance(record.get("event"), str) and isinstance(record.get("episode"), int):
            records.append(record)
    return records


def summarize_episodes(records: list[dict[str, Any]], planned: int = 0) -> dict[str, Any]:
    """The episodes of a sim journal, for summary.json: each with its robot and outcome, and counts per robot.

    An episode started but with no outcome is ``unfinished`` (the launch was cut short in it); one the
    journal marks ``interrupted`` (a sim restart) and then played again counts once, with ``replays``."""
    episodes: dict[int, dict[str, Any]] = {}
    complete = False
    for r in records:
        event, index = r["event"], r["episode"]
        if event == "start":
            previous = episodes.get(index, {})
            episodes[index] = {"episode": index, "robot": str(r.get("robot", "")), "seed": r.get("seed"),
                               "outcome": "unfinished", "time_s": None, "replays": previous.get("replays", 0)}
        elif event == "interrupted" and index in episodes:
            episodes[index]["replays"] += 1
        elif event in OUTCOMES and index in episodes:
            episodes[index]["outcome"] = event
            episodes[index]["time_s"] = round(float(r.get("episode_t", 0.0)), 3)
        elif event == "end":
            complete = True
    listed = [episodes[i] for i in sorted(episodes)]
    return {"schedule": {"planned": planned, "finished": sum(e["outcome"] != "unfinished" for e in listed),
                         "complete": complete},
            "episodes": listed, "robots": count_outcomes(listed)}


def count_outcomes(episodes: Iterable[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per robot ("everyone" for ""): episodes, goals, own_goals, timeouts, unfinished, median_time_to_goal_s.

    Each episode is a mapping with ``robot``, ``outcome`` (goal | own_goal | timeout | anything else =
    unfinished) and ``time_s``; the launcher's and the experiment's summaries count alike."""
    robots: dict[str, dict[str, Any]] = {}
    goals: dict[str, list[float]] = {}
    for e in episodes:
        name = e["robot"] or "everyone"
        row = robots.setdefault(name, {"episodes": 0, "goals": 0, "own_goals": 0, "timeouts": 0,
                                       "unfinished": 0, "median_time_to_goal_s": None})
        row["episodes"] += 1
        row[OUTCOMES.get(e["outcome"], "unfinished")] += 1
        if e["outcome"] == "goal":
            goals.setdefault(name, []).append(float(e["time_s"]))
    for name, times in goals.items():
        robots[name]["median_time_to_goal_s"] = round(statistics.median(times), 3)
    return robots


def write_summary(path: Path, summary: dict[str, Any]) -> Path:
    """Write a launch's summary.json atomically (a reader never sees half a file). Its fields:

    - ``format`` ("protege-launch-summary"), ``version`` (1)
    - ``team``, ``team_file`` (or null), ``run_dir`` (absolute), ``endpoint`` (the router the nodes used)
    - ``result``: completed (the main node finished the schedule) | interrupted (SIGINT/SIGTERM to the
      launcher) | failed (a required node failed for good, or the router exited) | duration (--duration
      passed) | stopped (a caller stopped the launcher); ``reason`` (the launcher's words), ``signal``
      (SIGINT, SIGTERM or null), ``exit_code`` (the launcher's; null when a caller stopped it)
    - ``started_at``, ``ended_at`` (local ISO 8601, seconds), ``duration_s`` (wall, 0.1 s)
    - ``nodes``: per node ``state`` (finished: exited 0 on its own; stopped: ended on the launcher's
      SIGTERM; killed: SIGKILLed after the grace period; failed: failed for good or awaiting a restart;
      exited: ended between two checks), ``exit_code``, ``restarts`` (in total), ``log`` (relative path)

    From the sim's journal (state/sim-episodes.jsonl; nothing when this launcher runs no sim):

    - ``schedule``: ``planned`` (0 = no fixed count), ``finished``, ``complete`` (the sim sent ``end``),
      ``journal`` (relative path, or null when there is none)
    - ``episodes``: per episode ``episode`` (the protocol's index, from 0; printed lines count from 1),
      ``robot`` ("" = everyone played), ``seed``, ``outcome`` (goal | own_goal | timeout | unfinished),
      ``time_s`` (sim s from its start to its outcome; null when unfinished), ``replays`` (sim restarts in it)
    - ``robots``: per robot ("everyone" for "") ``episodes``, ``goals``, ``own_goals``, ``timeouts``,
      ``unfinished``, ``median_time_to_goal_s`` (null without a goal)
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_atomically(path, json.dumps(summary, indent=2) + "\n")


def _plural(n: int, word: str) -> str:
    return f"{n} {word}" if n == 1 else f"{n} {word}s"


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """What the launcher prints of a summary: a few lines (the episodes one by one are in the file and were
    the sim's progress lines; here only the unfinished ones)."""
    code = summary["exit_code"]
    why = summary["reason"] + (f", {summary['signal']}" if summary.get("signal") else "")
    lines = [f"done: {why} (exit {'-' if code is None else code}) after {summary['duration_s']:.1f} s"]
    schedule = summary["schedule"]
    if not summary["episodes"]:
        where = "no episode started" if schedule["journal"] else "no sim journal in this run (the sim runs elsewhere)"
        lines.append(f"episodes: {where}")
    else:
        of = f"/{schedule['planned']}" if schedule["planned"] else ""
        lines.append(f"episodes: {schedule['finished']}{of} finished" +
                     ("" if schedule["complete"] else ", the schedule did not complete"))
        for robot, row in summary["robots"].items():
            median = row["median_time_to_goal_s"]
            text = (f"  {robot}: {_plural(row['episodes'], 'episode')}, goals {row['goals']}, own goals "
                    f"{row['own_goals']}, timeouts {row['timeouts']}")
            if row["unfinished"]:
                text += f", unfinished {row['unfinished']}"
            lines.append(text + (f", median time to goal {median:.1f} s" if median is not None else ""))
        for e in summary["episodes"]:
            if e["outcome"] == "unfinished":
                lines.append(f"  episode {e['episode'] + 1}{of} {e['robot'] or 'everyone'}: unfinished")
    by_state: dict[str, list[str]] = {}
    for name, node in summary["nodes"].items():
        label = node["state"] or "not started"
        if node["state"] in ("failed", "exited") and node["exit_code"] not in (None, 0):
            label += f" ({_describe_exit(node['exit_code'])})"
        by_state.setdefault(label, []).append(name)
    restarts = [f"{name} {node['restarts']}" for name, node in summary["nodes"].items() if node["restarts"]]
    lines.append("nodes: " + "; ".join(f"{', '.join(names)} {label}" for label, names in by_state.items()) +
                 ("; restarts: " + ", ".join(restarts) if restarts else "; no restarts"))
    return lines


def _iso(t: float) -> str:
    return datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")


class Launcher:
    """Runs one team. Use :meth:`run` (blocking) or :meth:`start` / :meth:`poll` / :meth:`stop`."""

    def __init__(self, team: Team, run_dir: Path | None = None, *, echo: IO[str] | None = None, quiet: bool = False,
                 python: str = sys.executable, grace_period: float = GRACE_PERIOD,
                 extra_env: dict[str, str] | None = None, specs: list[NodeSpec] | None = None,
                 only: list[str] | None = None, exclude: list[str] | None = None,
                 latest: Path | None = None) -> None:
        self.team = team
        self.specs = select_specs(specs if specs is not None else team.node_specs(), only, exclude)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = Path(run_dir or LATEST_RUN.parent / f"{team.name}-{stamp}-{os.getpid()}")
        # the discovery link the tools follow: `protege launch` passes runs/latest, so a --run-dir elsewhere is
        # still found from the launch's directory; by default the one beside the run folder
        self.latest = Path(latest) if latest is not None else self.run_dir.parent / LATEST_RUN.name
        # each node's output, prefixed; sys.stdout is looked up now (it may have been replaced since import)
        self.echo = None if quiet else (echo or sys.stdout)
        self.python = python
        self.grace_period = grace_period
        self.extra_env = dict(extra_env or {})
        self.endpoint: str = ""
        self.children: dict[str, _Child] = {}
        self._router: _Child | None = None
        self._echo_lock = threading.Lock()
        self._stop_requested = threading.Event()
        self._stop_reason = ""
        self._stop_result = ""  # the summary's `result` of a requested stop: interrupted | duration | stopped
        self._signal = ""  # the signal that stopped the launch, for the summary
        self._end: tuple[int | None, str, str] | None = None  # (exit code, reason, result) once the run is over
        self.summary_path: Path | None = None  # written once, when the launch ends
        self.started_wall = time.time()
        self._started = time.monotonic()
        self._secure_configs: dict[str, Path] = {}  # identity -> its zenoh config (a secure team)

    # ------------------------------------------------------------ output
    def say(self, text: str) -> None:
        self._emit("launcher", text)

    def _emit(self, name: str, line: str) -> None:
        if self.echo is None:
            return
        with self._echo_lock:
            self.echo.write(f"[{name}] {line.rstrip()}\n")
            self.echo.flush()

    def _pump(self, child: _Child, stream: IO[bytes]) -> None:
        with open(child.log_path, "ab") as log_file:
            for raw in iter(stream.readline, b""):
                log_file.write(raw)
                log_file.flush()
                self._emit(child.spec.name, raw.decode(errors="replace"))
        stream.close()

    # ------------------------------------------------------------ start
    def _env(self, name: str = "") -> dict[str, str]:
        env = dict(os.environ)
        env.update(self.extra_env)
        env[ROUTER_ENV] = self.endpoint
        env[PARENT_ENV] = str(os.getpid())
        env[TEAM_ENV] = self.team.name
        env[FIELD_ENV] = field_env(self.team.field_spec)  # every node's input bounds (runtime/bounds.py)
        env[STATE_DIR_ENV] = str((self.run_dir / "state").resolve())  # what a restarted node resumes from
        env[HEARTBEAT_DIR_ENV] = str(self._beats.resolve())
        env["PYTHONUNBUFFERED"] = "1"
        if self.team.zenoh.config:
            env[CONFIG_ENV] = str(Path(self.team.zenoh.config).resolve())
        if self._secure_configs:  # a secure team: each node connects with its own identity
            env[CONFIG_ENV] = str(self._secure_configs[name].resolve())
        return env

    @property
    def _beats(self) -> Path:
        return self.run_dir / "heartbeat"

    def _spawn(self, child: _Child, argv: list[str]) -> None:
        try:
            (self._beats / child.spec.name).unlink()  # the last life's heartbeat is not this one's
        except FileNotFoundError:
            pass
        child.process = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=self._env(child.spec.name), start_new_session=True,  # Ctrl-C reaches the launcher only
        )
        child.started_at = time.monotonic()
        child.started_wall = time.time()
        child.next_start = None
        child.hung = False
        assert child.process.stdout is not None
        child.reader = threading.Thread(target=self._pump, args=(child, child.process.stdout), daemon=True)
        child.reader.start()

    def _link_latest(self) -> Path | None:
        """Point the discovery link (`latest`, by default beside the run folder) at this run; the link, or None
        when it could not be made (a read-only directory: the printed export line still finds the run)."""
        link = self.latest
        try:
            link.parent.mkdir(parents=True, exist_ok=True)
            same_dir = link.parent.resolve() == self.run_dir.resolve().parent
            target = Path(self.run_dir.name) if same_dir else self.run_dir.resolve()
            if link.is_symlink() or link.exists():
                link.unlink()
            link.symlink_to(target)
        except OSError:
            return None
        return link

    def _node_argv(self, spec: NodeSpec) -> list[str]:
        path = self.run_dir / "config" / f"{spec.name}.json"
        return [self.python, "-m", spec.module, "--config", str(path)]

    def start(self, before_nodes: Callable[[str], None] | None = None) -> None:
        """Start the router, then every node. `before_nodes(endpoint)` runs once the router listens and before
        any node starts: a listener that must hear the run's first message subscribes there."""
        from .selfmodel import SelfModelError, ensure_self_models  # loads the sim and the learning: only now

        try:  # before anything runs: an imitator never starts without its self-model
            ensure_self_models(self.team, self.specs, self.say)
        except SelfModelError as exc:
            raise LaunchError(str(exc)) from None
        self.started_wall, self._started = time.time(), time.monotonic()
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config").mkdir(parents=True, exist_ok=True)
        self._beats.mkdir(parents=True, exist_ok=True)
        (self.run_dir / SUMMARY_NAME).unlink(missing_ok=True)  # a reused --run-dir: the tools must not read it as ended
        specs = self.specs
        for spec in specs:
            (self.run_dir / "config" / f"{spec.name}.json").write_text(json.dumps(spec.config, indent=2))
        if self.team.zenoh.router == "embedded":
            port = self.team.zenoh.port or free_port()
            if self.team.zenoh.port and wait_for_port(LOOPBACK, port, 0.1):
                raise LaunchError(
                    f"port {port} on {LOOPBACK} is in use (is another team running?); "
                    "stop it, or run with --set zenoh.port=0 to take any free port")
            self.endpoint = tcp_endpoint(port)
            router_argv = [self.python, "-m", "protege.runtime.router", "--listen", self.endpoint]
            if self.team.zenoh.secure:
                from .secure import run_configs

                self.endpoint = f"tls/{LOOPBACK}:{port}"
                # every spec of the team gets an identity, also those another host runs (--only/--except)
                every = {s.name: s for s in self.team.node_specs() + list(self.specs)}
                self._secure_configs = run_configs(Path(self.team.zenoh.secure), self.run_dir / "zenoh", self.team,
                                                   list(every.values()), self.endpoint)
                router_argv = [self.python, "-m", "protege.runtime.router",
                               "--zenoh-config", str(self._secure_configs["router"])]
            self._router = _Child(NodeSpec("router", "protege.runtime.router", {}, RestartPolicy(hang_timeout=0)),
                                  self.run_dir / "logs" / "router.log")
            self._spawn(self._router, router_argv)
            if not wait_for_port(LOOPBACK, port, ROUTER_READY_TIMEOUT):
                self.stop("router did not start")
                raise LaunchError(f"the embedded zenoh router did not listen on {self.endpoint} "
                                  f"within {ROUTER_READY_TIMEOUT:.0f} s; see {self._router.log_path}")
        else:
            self.endpoint = self.team.zenoh.router
        # what every tool finds the team by (runtime/zconfig.py find_run): its router and its name
        (self.run_dir / ENDPOINT_FILE).write_text(self.endpoint + "\n")
        (self.run_dir / TEAM_FILE).write_text(self.team.name + "\n")
        if before_nodes is not None:
            before_nodes(self.endpoint)
        linked = self._link_latest()  # only now: a launch that failed never hides the running one
        self.say(f"team {self.team.name}: router {self.endpoint}, logs in {self.run_dir}")
        if linked:
            self.say(f"the tools find it through {linked}; from another directory: "
                     f"export {RUN_ENV}={self.run_dir.resolve()}")
        else:
            self.say(f"the tools find it with: export {RUN_ENV}={self.run_dir.resolve()}")
        for spec in specs:
            child = _Child(spec, self.run_dir / "logs" / f"{spec.name}.log")
            self.children[spec.name] = child
            self._spawn(child, self._node_argv(spec))
            self.say(f"started {spec.name} (pid {child.process.pid}): python -m {spec.module}")

    # ------------------------------------------------------------ supervise
    def main_exited(self) -> bool:
        """Whether a main node (the sim) has exited and the next :meth:`poll` will end the run: a listener
        can take its last messages first, while the router still runs."""
        return any(c.spec.main and not c.done and c.process is not None and c.process.poll() is not None
                   for c in self.children.values())

    def poll(self) -> LaunchResult | None:
        """Check every child once; restart per policy. Returns a result when the run is over."""
        now = time.monotonic()
        if self._router is not None and self._router.process and self._router.process.poll() is not None:
            code = self._router.process.returncode
            return self._finish(1, f"the zenoh router exited ({_describe_exit(code)})", "failed")
        for child in self.children.values():
            if child.done:
                continue
            if child.next_start is not None:
                if now >= child.next_start:
                    self._spawn(child, self._node_argv(child.spec))
                    self.say(f"restarted {child.spec.name} (pid {child.process.pid}), restart {child.restarts}"
                             f"/{child.spec.policy.max_restarts}")
                continue
            assert child.process is not None
            code = child.process.poll()
            if code is None:
                self._watch(child, now)
                continue
            spec = child.spec
            if child.hung:
                self.say(f"{spec.name} was hung; killed")
            elif code == 0:
                child.done = True
                child.end_state, child.exit_code = "finished", 0
                self.say(f"{spec.name} finished")
                if spec.main:
                    return self._finish(0, f"{spec.name} finished the run", "completed")
                continue
            self.say(f"{spec.name} failed: {_describe_exit(code)}; log: {child.log_path}")
            if code == CONFIG_ERROR_EXIT and not child.hung:
                self.say(f"{spec.name} cannot run as configured (a bad setting, or a device it names is missing: "
                         "its last lines say which); not restarting it")
            elif spec.policy.restart == "on-failure" and child.restarts < spec.policy.max_restarts:
                child.exit_code = code  # the last failure, should the run end before the restart
                child.restarts += 1
                child.total_restarts += 1
                delay = RESTART_BACKOFF * (2 ** (child.restarts - 1))
                child.next_start = now + delay
                self.say(f"restarting {spec.name} in {delay:.1f} s")
                continue
            child.done = True
            child.end_state, child.exit_code = "failed", code
            if spec.policy.required or spec.main:
                return self._finish(1, f"required node {spec.name} failed ({_describe_exit(code)})", "failed")
            self.say(f"{spec.name} is not required; the team goes on without it")
        if self._stop_requested.is_set():
            code = 130 if self._stop_result == "interrupted" else 0
            return self._finish(code, self._stop_reason, self._stop_result)
        return None

    def _watch(self, child: _Child, now: float) -> None:
        """A running child: reset its restart count once it has been stable; kill it when its heartbeat stopped."""
        policy = child.spec.policy
        if child.restarts and now - child.started_at >= policy.stable_period:
            self.say(f"{child.spec.name} stable for {policy.stable_period:g} s; its restart count "
                     f"({child.restarts}) is back to 0")
            child.restarts = 0
        if policy.hang_timeout <= 0 or child.hung:
            return
        try:
            last = (self._beats / child.spec.name).stat().st_mtime
        except FileNotFoundError:
            return  # no first heartbeat yet: still starting (an imitator may learn its self-model for minutes)
        silent = time.time() - last
        if silent < policy.hang_timeout:
            return
        assert child.process is not None
        self.say(f"{child.spec.name} is hung: no heartbeat for {silent:.1f} s while its process "
                 f"(pid {child.process.pid}, {_process_state(child.process.pid)}) lives; killing it "
                 f"(its threads' stacks: {child.log_path})")
        child.hung = True
        _kill_with_stacks([child.process], reap=False)  # SIGTERM would wait behind a stopped or stuck process;
        # poll() reaps it (a process in uninterruptible sleep dies only when its system call returns)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._signal = self._signal or signal.Signals(signum).name
        self.request_stop("interrupted")

    def request_stop(self, reason: str = "interrupted", result: str = "") -> None:
        """End the run at the next :meth:`poll`; `result` names the end in summary.json (default: interrupted
        for the reason "interrupted", exit 130; else stopped, exit 0)."""
        self._stop_reason = reason
        self._stop_result = result or ("interrupted" if reason == "interrupted" else "stopped")
        self._stop_requested.set()

    def _finish(self, code: int, reason: str, result: str) -> LaunchResult:
        if self._end is None:
            self._end = (code, reason, result)
        self.stop(reason)
        return LaunchResult(code, reason, self.run_dir, {n: c.total_restarts for n, c in self.children.items()},
                            self.summary_path)

    def stop(self, reason: str = "") -> None:
        """SIGTERM every process (the sim, the other nodes, the router last), SIGKILL what is left after the
        grace period; then, once per launch, write runs/<run>/summary.json and print its short form."""
        if reason:
            self.say(f"stopping: {reason}")
        children = [c for c in reversed(list(self.children.values())) if c.process is not None]
        # the sim (the clock master) first: it stops ticking before its lockstep members leave, so their
        # leaving is no news to it even when this launcher is descheduled between two signals
        children.sort(key=lambda c: c.spec.kind != "sim")
        signalled = set()
        for c in children:
            if c.process.poll() is None:
                _signal_group(c.process, signal.SIGTERM)
                signalled.add(c.spec.name)
        deadline = time.monotonic() + self.grace_period
        self._reap(children, deadline, signalled)
        # the router only once the nodes are gone: a node closing its session (or blocked in a lockstep ack) while
        # the router shuts down could wait on a link nobody drains, past the grace period
        if self._router is not None and self._router.process is not None:
            if self._router.process.poll() is None:
                _signal_group(self._router.process, signal.SIGTERM)
                signalled.add(self._router.spec.name)
            self._reap([self._router], time.monotonic() + self.grace_period, signalled)
        for c in list(self.children.values()) + ([self._router] if self._router else []):
            if c.reader is not None:
                c.reader.join(timeout=1.0)
        if self.children and self.summary_path is None:
            self._summarize(*(self._end or (None, reason or "stopped", "stopped")))

    def _reap(self, children: list[_Child], deadline: float, signalled: set[str]) -> None:
        """Wait for the signalled `children` until `deadline`, SIGKILL the ones still there; record how each
        ended, and how long each signalled one took to stop (all are watched at once, so each time is its own)."""
        signalled_at = deadline - self.grace_period
        waiting = list(children)
        while True:
            for c in list(waiting):
                if c.process.poll() is not None:
                    waiting.remove(c)
                    if c.spec.name in signalled:
                        c.stop_s = round(time.monotonic() - signalled_at, 2)
            if not waiting or time.monotonic() >= deadline:
                break
            time.sleep(0.02)
        for c in waiting:
            self.say(f"{c.spec.name} (pid {c.process.pid}) ignored SIGTERM for {self.grace_period:g} s; killing it "
                     f"(its threads' stacks: {c.log_path})")
            c.end_state = "killed"
        _kill_with_stacks([c.process for c in waiting])
        for c in children:
            if not c.end_state:
                c.end_state = "stopped" if c.spec.name in signalled else "failed" if c.next_start else "exited"
            if c.exit_code is None or c.spec.name in signalled:
                c.exit_code = c.process.returncode

    def summary(self, code: int | None, reason: str, result: str) -> dict[str, Any]:
        """What :func:`write_summary` writes for this launch, as it stands now."""
        now = time.time()
        journal = self.run_dir / "state" / SIM_JOURNAL
        episodes = summarize_episodes(read_journal(journal), self.team.episodes.count)
        episodes["schedule"]["journal"] = str(journal.relative_to(self.run_dir)) if journal.is_file() else None
        nodes = {name: {"state": c.end_state, "exit_code": c.exit_code, "restarts": c.total_restarts,
                        "stop_s": c.stop_s, "log": str(c.log_path.relative_to(self.run_dir))}
                 for name, c in self.children.items()}
        return {"format": SUMMARY_FORMAT, "version": SUMMARY_VERSION, "team": self.team.name,
                "team_file": str(Path(self.team.source).resolve()) if self.team.source else None,
                "run_dir": str(self.run_dir.resolve()), "endpoint": self.endpoint, "result": result,
                "reason": reason, "signal": self._signal or None, "exit_code": code,
                "started_at": _iso(self.started_wall), "ended_at": _iso(now),
                "duration_s": round(time.monotonic() - self._started, 1), "nodes": nodes, **episodes}

    def _summarize(self, code: int | None, reason: str, result: str) -> None:
        summary = self.summary(code, reason, result)
        try:
            self.summary_path = write_summary(self.run_dir / SUMMARY_NAME, summary)
        except OSError as exc:  # a full disk or a removed run folder: say so, the launch still ends
            self.say(f"could not write {self.run_dir / SUMMARY_NAME}: {exc}")
        for line in summary_lines(summary):
            self.say(line)
        if self.summary_path is not None:
            self.say(f"summary: {self.summary_path}")

    def run(self, duration: float | None = None, install_signals: bool = True,
            on_poll: Callable[["Launcher"], None] | None = None) -> LaunchResult:
        """Start the team and supervise it until it ends, fails, is interrupted or `duration` passes."""
        if install_signals:
            signal.signal(signal.SIGINT, self._on_signal)
            signal.signal(signal.SIGTERM, self._on_signal)
        try:
            self.start()
        except Exception:
            self.stop()
            raise
        deadline = None if duration is None else time.monotonic() + duration
        while True:
            result = self.poll()
            if result is not None:
                return result  # the summary's first line said how it ended
            if on_poll is not None:
                on_poll(self)
            if deadline is not None and time.monotonic() >= deadline:
                self.request_stop(f"--duration {duration:g} s elapsed", "duration")
            self._stop_requested.wait(0.1)


def _process_state(pid: int) -> str:
    """The kernel's word for a process (``T`` stopped, ``D`` waiting on a device, ...), for the hung report."""
    names = {"R": "running", "S": "sleeping", "D": "in uninterruptible wait", "T": "stopped", "t": "traced",
             "Z": "a zombie"}
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return "state unknown"
    return f"state {state}: {names.get(state, '?')}"


def _kill_with_stacks(processes: list[subprocess.Popen], reap: bool = True) -> None:
    """SIGKILL the nodes' process groups, after asking each node to write its threads' stacks to its log
    (a stopped process writes them only if continued; one without the handler ends at the signal)."""
    if not processes:
        return
    for p in processes:
        try:
            p.send_signal(STACK_DUMP_SIGNAL)  # the node only: its children are not ours to ask
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + STACK_DUMP_WAIT
    for p in processes:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass
    for p in processes:
        _signal_group(p, signal.SIGKILL)
        if reap:
            p.wait()


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)  # the node and anything it started
    except (ProcessLookupError, PermissionError):
        try:
            process.send_signal(sig)
        except ProcessLookupError:
            pass
