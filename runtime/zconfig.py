"""The one place that builds zenoh configurations, and the one rule by which a client finds its team.

Default topology on one machine: the launcher opens a router on
``tcp/127.0.0.1:<port>``; every node is a client that connects to it. Multicast
scouting is always off unless a user's own config file turns it on. A user's
config file (``--zenoh-config`` or the ``ZENOH_CONFIG`` environment variable)
replaces the default entirely, for multi-host deployments.

Every client (a node, a tool, a python-can bus, an adapter) finds its router with
:func:`find_router` and its team with :func:`find_team`, from the same run folder: the one
``$PROTEGE_RUN`` names, else the newest launch's ``runs/latest``. A run folder holds the
router's ``endpoint`` and the ``team`` name (the launcher writes both once its router is up).
An explicit argument or ``$PROTEGE_ROUTER`` / ``$PROTEGE_TEAM`` win over the folder; with no
endpoint anywhere there is no team (:class:`NoTeamError`), never a guessed default port.
Each choice says where it came from, so an error can tell the user which rule sent it there.
"""

from __future__ import annotations

import json
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Mapping

import zenoh

#: Environment variable through which the launcher tells every node where the router is.
ROUTER_ENV = "PROTEGE_ROUTER"
#: Environment variable naming the team (the launcher sets it for every node it starts).
TEAM_ENV = "PROTEGE_TEAM"
#: Environment variable naming a run folder: the launcher prints ``export PROTEGE_RUN=<folder>``.
RUN_ENV = "PROTEGE_RUN"
#: Environment variable (zenoh's own) naming a user config file.
CONFIG_ENV = "ZENOH_CONFIG"
LOOPBACK = "127.0.0.1"
#: zenoh's customary router port: the embedded router's default (team file `zenoh.port`). Never a client's guess.
DEFAULT_PORT = 7447
#: The discovery link: the launcher points it at the newest run folder (relative to the working directory).
LATEST_RUN = Path("runs") / "latest"
#: What a run folder holds for discovery: the router endpoint and the team name, one line each.
ENDPOINT_FILE = "endpoint"
TEAM_FILE = "team"
LATEST_ENDPOINT_FILE = LATEST_RUN / ENDPOINT_FILE
#: The team of a client that was told none: every team on its router (``protege/*/...``).
ANY_TEAM = "*"
#: s a tool waits for a TCP connection to its router before saying there is no team (a refused port: at once).
PROBE_TIMEOUT = 1.0


class ZenohConfigError(ValueError):
    """A zenoh configuration that cannot be used."""


class NoTeamError(ZenohConfigError):
    """No router to connect to: nothing given, nothing in the environment, no run folder. One line for the user."""


@dataclass(frozen=True)
class RunFolder:
    """A launch's run folder as a client finds it: where it is, its router and its team."""

    path: Path
    endpoint: str
    team: str  # "" when the folder names none (a launch before the team file was recorded)
    how: str  # how it was found: "$PROTEGE_RUN" or the link's path (runs/latest)

    def ended(self) -> str:
        """Why the launch ended, from its summary.json ("" while it runs, or when it left none)."""
        try:
            summary = json.loads((self.path / "summary.json").read_text())
        except (OSError, ValueError):
            return ""
        if not isinstance(summary, dict):
            return ""
        return f"{summary.get('reason') or summary.get('result') or 'ended'} at {summary.get('ended_at', '?')}"


def _line(path: Path) -> str:
    try:
        return path.read_text().strip() if path.is_file() else ""
    except OSError:
        return ""


def read_run(path: str | Path, how: str = "") -> RunFolder | None:
    """The run folder at `path` (a folder or the link to one), or None when it records no endpoint."""
    path = Path(path)
    endpoint = _line(path / ENDPOINT_FILE)
    if not endpoint:
        return None
    return RunFolder(path, endpoint, _line(path / TEAM_FILE), how or str(path))


def find_run(*, env: Mapping[str, str] | None = None, latest: str | Path | None = None) -> RunFolder | None:
    """The run folder clients take their team from: ``$PROTEGE_RUN``, else the newest launch's link
    (``runs/latest`` in the working directory); None when neither records an endpoint."""
    env = os.environ if env is None else env
    if env.get(RUN_ENV):
        return read_run(env[RUN_ENV], f"${RUN_ENV}")
    return read_run(LATEST_RUN if latest is None else latest)


@dataclass(frozen=True)
class RouterChoice:
    """A router endpoint and the rule that picked it (so a tool can say why it connects there)."""

    endpoint: str
    source: Literal["argument", "environment", "run"]
    detail: str = ""  # the variable or run folder it was read from
    run: RunFolder | None = None  # the run folder, for source "run"

    def describe(self) -> str:
        """E.g. ``tcp/127.0.0.1:40211 (the newest run's, from runs/latest/endpoint)``."""
        return f"{self.endpoint} ({self.why()})"

    def why(self) -> str:
        return {"argument": "given explicitly", "environment": f"from ${ROUTER_ENV}",
                "run": f"the newest run's, from {self.detail}"}[self.source]

    def found(self) -> str:
        """How it was found, for the one-line "no team at ..." message."""
        return {"argument": "given with --router", "environment": f"found in ${ROUTER_ENV}",
                "run": f"found in {self.detail}"}[self.source]


def nowhere(env: Mapping[str, str] | None = None) -> str:
    """The one line for a client that found no endpoint at all."""
    env = os.environ if env is None else env
    link = f"${RUN_ENV}={env[RUN_ENV]} holds no {ENDPOINT_FILE}" if env.get(RUN_ENV) else f"no {LATEST_ENDPOINT_FILE}"
    return (f"no team found: no --router, ${ROUTER_ENV} unset, {link} (start one with `protege launch TEAM.toml` "
            f"here, or export the {RUN_ENV}=<run folder> line it prints)")


def find_router(explicit: str | None = None, *, env: Mapping[str, str] | None = None,
                latest: str | Path | None = None) -> RouterChoice:
    """The router a client should reach, in the one order every part of protege uses.

    1. `explicit` (``--router``, an adapter's ``router`` option, python-can's ``router=``);
    2. ``$PROTEGE_ROUTER`` (the launcher sets it for every node it starts);
    3. the endpoint of the run folder :func:`find_run` finds (``$PROTEGE_RUN``, else ``runs/latest``).

    Nothing found is a :class:`NoTeamError`: a client never guesses a port. A zenoh config file
    (``ZENOH_CONFIG``) is not a router choice: when one is given it replaces the default configuration,
    connect endpoints included (see :func:`client_settings_for`).
    """
    if explicit:
        return RouterChoice(explicit, "argument")
    env = os.environ if env is None else env
    if env.get(ROUTER_ENV):
        return RouterChoice(env[ROUTER_ENV], "environment", ROUTER_ENV)
    run = find_run(env=env, latest=latest)
    if run is None:
        raise NoTeamError(nowhere(env))
    detail = f"{run.how}/{ENDPOINT_FILE}" if run.how != f"${RUN_ENV}" else f"{run.path}/{ENDPOINT_FILE} (${RUN_ENV})"
    return RouterChoice(run.endpoint, "run", detail, run)


@dataclass(frozen=True)
class TeamChoice:
    """The team a tool works on, and the rule that picked it."""

    name: str  # ANY_TEAM: every team on the router
    source: Literal["argument", "environment", "run", "any"]
    detail: str = ""

    @property
    def prefix(self) -> str:
        return f"protege/{self.name}"

    def describe(self) -> str:
        why = {"argument": "given with --team", "environment": f"from ${TEAM_ENV}", "run": f"from {self.detail}",
               "any": f"every team: no --team, ${TEAM_ENV} unset, no team file in a run folder"}[self.source]
        return f"team {self.name} ({why})"


def find_team(explicit: str | None = None, *, env: Mapping[str, str] | None = None,
              run: RunFolder | None = None, latest: str | Path | None = None) -> TeamChoice:
    """The team a client works on: `explicit` (``--team``), else ``$PROTEGE_TEAM``, else the ``team`` file of
    `run` (by default the run folder :func:`find_run` finds), else every team on the router (``*``)."""
    if explicit:
        return TeamChoice(explicit, "argument")
    env = os.environ if env is None else env
    if env.get(TEAM_ENV):
        return TeamChoice(env[TEAM_ENV], "environment")
    run = run or find_run(env=env, latest=latest)
    if run is not None and run.team:
        return TeamChoice(run.team, "run", f"{run.how}/{TEAM_FILE}" if not run.how.startswith("$")
                          else f"{run.path}/{TEAM_FILE} ({run.how})")
    return TeamChoice(ANY_TEAM, "any")


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port that is free on `host` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def tcp_endpoint(port: int, host: str = LOOPBACK) -> str:
    return f"tcp/{host}:{port}"


@dataclass
class ZenohSettings:
    """What a node needs to reach the zenoh network."""

    mode: str = "client"  # "client" | "peer" | "router"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None  # replaces everything above when set
    router: RouterChoice | None = None  # how `connect` was chosen (for error messages); None = set by hand
    # a tool's session: fail at once (zenoh.ZError) when no router accepts a TCP connection, instead of after
    # zenoh's connect timeout; nodes keep waiting the timeout (their router may be restarting)
    fail_fast: bool = False
    no_router: str = ""  # why there is no endpoint (find_router's NoTeamError), said when a session is opened

    @classmethod
    def from_env(cls, mode: str = "client") -> "ZenohSettings":
        """Settings from the environment the launcher (or a user) prepared: ``ZENOH_CONFIG`` if set,
        else (for a client) the router :func:`find_router` picks. With none, the settings say why only when a
        session is opened from them (a node handed its session never opens one)."""
        if mode != "client":
            return cls(mode=mode, config_file=os.environ.get(CONFIG_ENV) or None)
        try:
            return client_settings_for()
        except NoTeamError as exc:
            return cls(mode="client", no_router=str(exc))

    def build(self) -> zenoh.Config:
        return build_config(self)

    def where(self) -> str:
        """Where these settings connect, and why: for error messages."""
        if self.config_file:
            return f"the endpoints of the zenoh config file {self.config_file}"
        if self.router is not None and self.connect == [self.router.endpoint]:
            return self.router.describe()
        return ", ".join(self.connect) or "no endpoint"


def client_settings_for(router: str | None = None, config_file: str | None = None, *,
                        fail_fast: bool = False) -> ZenohSettings:
    """A client's settings: an explicit `router` wins; else a config file (`config_file`, else
    ``$ZENOH_CONFIG``) replaces the defaults; else the router :func:`find_router` picks (NoTeamError when
    there is none). `fail_fast`: a tool's session (see :class:`ZenohSettings`)."""
    if not router:
        config_file = config_file or os.environ.get(CONFIG_ENV) or None
        if config_file:
            return ZenohSettings(mode="client", config_file=config_file, fail_fast=fail_fast)
    choice = find_router(router)
    return ZenohSettings(mode="client", connect=[choice.endpoint], router=choice, fail_fast=fail_fast)


def build_config(settings: ZenohSettings) -> zenoh.Config:
    """A zenoh.Config for `settings`: the user's file if given, else the loopback default.

    A user's file that does not mention multicast scouting gets it turned off
    (zenoh's own default is on); only an explicit ``enabled: true`` turns it on.
    """
    if settings.config_file:
        path = Path(settings.config_file)
        if not path.is_file():
            raise ZenohConfigError(f"zenoh config file {path} does not exist")
        try:
            conf = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise ZenohConfigError(f"zenoh config file {path} is not valid: {exc}") from None
        if json.loads(conf.get_json("scouting/multicast/enabled")) is None:
            conf.insert_json5("scouting/multicast/enabled", "false")
        return conf
    if settings.mode not in ("client", "peer", "router"):
        raise ZenohConfigError(f"zenoh mode {settings.mode!r}: use client, peer or router")
    if settings.mode == "client" and not settings.connect:
        if settings.no_router:
            raise NoTeamError(settings.no_router)
        raise ZenohConfigError(
            f"a client needs a router to connect to: set {ROUTER_ENV}=tcp/127.0.0.1:<port>, "
            f"or pass a zenoh config file (--zenoh-config or {CONFIG_ENV})"
        )
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    # gossip only tells peers about each other through the router; it never leaves the links we opened
    conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    if settings.mode == "router":  # read-only admin space: `protege keys`/`show` ask it who publishes and subscribes
        conf.insert_json5("adminspace", '{"enabled": true, "permissions": {"read": true, "write": false}}')
    if settings.mode == "client":
        # give up quickly if the router is not there, and keep retrying after a router restart
        conf.insert_json5("connect/timeout_ms", "5000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


def router_settings(port: int | None = None, host: str = LOOPBACK) -> ZenohSettings:
    """The embedded router the launcher opens."""
    return ZenohSettings(mode="router", listen=[tcp_endpoint(port or free_port(host), host)])


def client_settings(router_endpoint: str) -> ZenohSettings:
    return ZenohSettings(mode="client", connect=[router_endpoint])


def _host_port(endpoint: str) -> tuple[str, int] | None:
    """(host, port) of a tcp/ or tls/ endpoint (``tls/host:port#iface=lo`` too); None for another transport."""
    proto, _, rest = endpoint.partition("/")
    if proto not in ("tcp", "tls") or ":" not in rest:
        return None
    host, _, port = rest.split("#", 1)[0].split("?", 1)[0].rpartition(":")
    return (host.strip("[]"), int(port)) if port.isdigit() else None


def reachable(endpoints: list[str], timeout: float = PROBE_TIMEOUT) -> bool:
    """True when one of `endpoints` accepts a TCP connection within `timeout` s, or one cannot be probed so
    (another transport: zenoh will tell); a refused port answers at once."""
    probed = [hp for hp in map(_host_port, endpoints) if hp is not None]
    if len(probed) < len(endpoints) or not endpoints:
        return True
    deadline = time.monotonic() + timeout
    for host, port in probed:
        try:
            with socket.create_connection((host, port), timeout=max(0.05, deadline - time.monotonic())):
                return True
        except OSError:
            continue
    return False


def _endpoints(settings: ZenohSettings, conf: zenoh.Config) -> list[str]:
    if not settings.config_file:
        return list(settings.connect)
    try:
        found = json.loads(conf.get_json("connect/endpoints"))
    except (ValueError, zenoh.ZError):
        return []
    if isinstance(found, dict):  # per-mode endpoints: {router: [...], peer: [...], client: [...]}
        found = found.get(settings.mode, [])
    return [str(e) for e in found] if isinstance(found, list) else []


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session (a context manager) for `settings`; a `fail_fast` client whose router refuses
    TCP connections gets zenoh.ZError within :data:`PROBE_TIMEOUT` s instead of zenoh's connect timeout."""
    conf = build_config(settings)
    if settings.fail_fast and settings.mode == "client":
        endpoints = _endpoints(settings, conf)
        if not reachable(endpoints):
            raise zenoh.ZError(f"nothing accepts connections at {', '.join(endpoints)}")
    return zenoh.open(conf)


def wait_for_port(host: str, port: int, timeout: float) -> bool:
    """True once something accepts TCP connections on host:port (a router that is up), False after `timeout` s."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            time.sleep(0.05)
    return False
