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
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import IO, Callable

from .bounds import FIELD_ENV, field_env
from .node import CONFIG_ERROR_EXIT, HEARTBEAT_DIR_ENV, PARENT_ENV
from .team import NodeSpec, RestartPolicy, Team
from .zconfig import CONFIG_ENV, LOOPBACK, ROUTER_ENV, free_port, tcp_endpoint

#: Environment variable naming the run's state directory: the sim's schedule journal lives there.
STATE_DIR_ENV = "PROTEGE_STATE_DIR"
#: Seconds a stopping node gets between SIGTERM and SIGKILL.
GRACE_PERIOD = 3.0
#: Seconds to wait for the embedded router to accept connections.
ROUTER_READY_TIMEOUT = 10.0
#: First restart delay; doubles with each restart of the same node.
RESTART_BACKOFF = 0.5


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


@dataclass
class LaunchResult:
    exit_code: int
    reason: str
    run_dir: Path
    restarts: dict[str, int] = field(default_factory=dict)


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def wait_for_port(host: str, port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False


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


class Launcher:
    """Runs one team. Use :meth:`run` (blocking) or :meth:`start` / :meth:`poll` / :meth:`stop`."""

    def __init__(self, team: Team, run_dir: Path | None = None, *, echo: IO[str] | None = None, quiet: bool = False,
                 python: str = sys.executable, grace_period: float = GRACE_PERIOD,
                 extra_env: dict[str, str] | None = None, specs: list[NodeSpec] | None = None,
                 only: list[str] | None = None, exclude: list[str] | None = None) -> None:
        self.team = team
        self.specs = select_specs(specs if specs is not None else team.node_specs(), only, exclude)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        self.run_dir = Path(run_dir or Path("runs") / f"{team.name}-{stamp}-{os.getpid()}")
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
        env["PROTEGE_TEAM"] = self.team.name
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

    def _node_argv(self, spec: NodeSpec) -> list[str]:
        path = self.run_dir / "config" / f"{spec.name}.json"
        return [self.python, "-m", spec.module, "--config", str(path)]

    def start(self) -> None:
        (self.run_dir / "logs").mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config").mkdir(parents=True, exist_ok=True)
        self._beats.mkdir(parents=True, exist_ok=True)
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
        (self.run_dir / "endpoint").write_text(self.endpoint + "\n")
        latest = self.run_dir.parent / "latest"  # only now: a launch that failed never hides the running one
        try:
            if latest.is_symlink() or latest.exists():
                latest.unlink()
            latest.symlink_to(self.run_dir.name)
        except OSError:
            pass
        self.say(f"team {self.team.name}: router {self.endpoint}, logs in {self.run_dir}")
        self.say(f"watch the traffic: protege spy 'protege/{self.team.name}/**' --router {self.endpoint}")
        for spec in specs:
            child = _Child(spec, self.run_dir / "logs" / f"{spec.name}.log")
            self.children[spec.name] = child
            self._spawn(child, self._node_argv(spec))
            self.say(f"started {spec.name} (pid {child.process.pid}): python -m {spec.module}")

    # ------------------------------------------------------------ supervise
    def poll(self) -> LaunchResult | None:
        """Check every child once; restart per policy. Returns a result when the run is over."""
        now = time.monotonic()
        if self._router is not None and self._router.process and self._router.process.poll() is not None:
            code = self._router.process.returncode
            return self._finish(1, f"the zenoh router exited ({_describe_exit(code)})")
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
                self.say(f"{spec.name} finished")
                if spec.main:
                    return self._finish(0, f"{spec.name} finished the run")
                continue
            self.say(f"{spec.name} failed: {_describe_exit(code)}; log: {child.log_path}")
            if code == CONFIG_ERROR_EXIT and not child.hung:
                self.say(f"{spec.name} rejected its configuration; not restarting it")
            elif spec.policy.restart == "on-failure" and child.restarts < spec.policy.max_restarts:
                child.restarts += 1
                child.total_restarts += 1
                delay = RESTART_BACKOFF * (2 ** (child.restarts - 1))
                child.next_start = now + delay
                self.say(f"restarting {spec.name} in {delay:.1f} s")
                continue
            child.done = True
            if spec.policy.required or spec.main:
                return self._finish(1, f"required node {spec.name} failed ({_describe_exit(code)})")
            self.say(f"{spec.name} is not required; the team goes on without it")
        if self._stop_requested.is_set():
            return self._finish(130 if self._stop_reason == "interrupted" else 0, self._stop_reason)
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
                 f"(pid {child.process.pid}, {_process_state(child.process.pid)}) lives; killing it")
        child.hung = True
        _signal_group(child.process, signal.SIGKILL)  # SIGTERM would wait behind a stopped or stuck process

    def request_stop(self, reason: str = "interrupted") -> None:
        self._stop_reason = reason
        self._stop_requested.set()

    def _finish(self, code: int, reason: str) -> LaunchResult:
        self.stop(reason)
        return LaunchResult(code, reason, self.run_dir, {n: c.total_restarts for n, c in self.children.items()})

    def stop(self, reason: str = "") -> None:
        """SIGTERM every process (nodes first, router last), SIGKILL what is left after the grace period."""
        if reason:
            self.say(f"stopping: {reason}")
        procs = [c.process for c in reversed(list(self.children.values())) if c.process is not None]
        if self._router is not None and self._router.process is not None:
            procs.append(self._router.process)
        for p in procs:
            if p.poll() is None:
                _signal_group(p, signal.SIGTERM)
        deadline = time.monotonic() + self.grace_period
        for p in procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                self.say(f"pid {p.pid} ignored SIGTERM; killing it")
                _signal_group(p, signal.SIGKILL)
                p.wait()
        for c in list(self.children.values()) + ([self._router] if self._router else []):
            if c.reader is not None:
                c.reader.join(timeout=1.0)

    def run(self, duration: float | None = None, install_signals: bool = True,
            on_poll: Callable[["Launcher"], None] | None = None) -> LaunchResult:
        """Start the team and supervise it until it ends, fails, is interrupted or `duration` passes."""
        if install_signals:
            signal.signal(signal.SIGINT, lambda *_: self.request_stop("interrupted"))
            signal.signal(signal.SIGTERM, lambda *_: self.request_stop("interrupted"))
        try:
            self.start()
        except Exception:
            self.stop()
            raise
        deadline = None if duration is None else time.monotonic() + duration
        while True:
            result = self.poll()
            if result is not None:
                self.say(f"done: {result.reason} (exit {result.exit_code})")
                return result
            if on_poll is not None:
                on_poll(self)
            if deadline is not None and time.monotonic() >= deadline:
                self.request_stop(f"--duration {duration:g} s elapsed")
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


def _signal_group(process: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(process.pid, sig)  # the node and anything it started
    except (ProcessLookupError, PermissionError):
        try:
            process.send_signal(sig)
        except ProcessLookupError:
            pass
