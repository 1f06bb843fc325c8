"""The one place that builds zenoh configurations.

Default topology on one machine: the launcher opens a router on
``tcp/127.0.0.1:<port>``; every node is a client that connects to it. Multicast
scouting is always off unless a user's own config file turns it on. A user's
config file (``--zenoh-config`` or the ``ZENOH_CONFIG`` environment variable)
replaces the default entirely, for multi-host deployments.

Every client (a node, a tool, a python-can bus, an adapter) finds its router
with :func:`find_router`, in one documented order: an explicit argument, then
``PROTEGE_ROUTER``, then the newest launched run's ``runs/latest/endpoint``,
then ``tcp/127.0.0.1:7447``. It also says where the endpoint came from, so an
error can tell the user which rule picked a router that is not there.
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
#: Environment variable (zenoh's own) naming a user config file.
CONFIG_ENV = "ZENOH_CONFIG"
LOOPBACK = "127.0.0.1"
#: zenoh's customary router port: the embedded router's default (team file `zenoh.port`).
DEFAULT_PORT = 7447
#: Where the launcher records the router endpoint of the newest run.
LATEST_ENDPOINT_FILE = Path("runs") / "latest" / "endpoint"


class ZenohConfigError(ValueError):
    """A zenoh configuration that cannot be used."""


@dataclass(frozen=True)
class RouterChoice:
    """A router endpoint and the rule that picked it (so a tool can say why it connects there)."""

    endpoint: str
    source: Literal["argument", "environment", "latest-run", "default"]
    detail: str = ""  # the variable or file it was read from

    def describe(self) -> str:
        """E.g. ``tcp/127.0.0.1:7447 (the default: no argument, PROTEGE_ROUTER unset, no runs/latest/endpoint)``."""
        why = {
            "argument": "given explicitly",
            "environment": f"from ${ROUTER_ENV}",
            "latest-run": f"the newest run's, from {self.detail}",
            "default": f"the default: no argument, ${ROUTER_ENV} unset, no {self.detail}",
        }[self.source]
        return f"{self.endpoint} ({why})"


def find_router(explicit: str | None = None, *, env: Mapping[str, str] | None = None,
                latest_file: str | Path | None = None) -> RouterChoice:
    """The router a client should reach, in the one order every part of protege uses.

    1. `explicit` (``--router``, an adapter's ``router`` option, python-can's ``router=``);
    2. ``$PROTEGE_ROUTER`` (the launcher sets it for every node it starts);
    3. the endpoint the newest ``protege launch`` wrote to ``runs/latest/endpoint`` (relative to the
       working directory), so tools started beside a running team find it;
    4. ``tcp/127.0.0.1:7447``, zenoh's customary port.

    A zenoh config file (``ZENOH_CONFIG``) is not a router choice: when one is given it replaces the
    default configuration, connect endpoints included (see :func:`client_settings_for`).
    """
    if explicit:
        return RouterChoice(explicit, "argument")
    env = os.environ if env is None else env
    if env.get(ROUTER_ENV):
        return RouterChoice(env[ROUTER_ENV], "environment", ROUTER_ENV)
    path = Path(LATEST_ENDPOINT_FILE if latest_file is None else latest_file)
    try:
        recorded = path.read_text().strip() if path.is_file() else ""
    except OSError:
        recorded = ""
    if recorded:
        return RouterChoice(recorded, "latest-run", str(path))
    return RouterChoice(tcp_endpoint(DEFAULT_PORT), "default", str(path))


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

    @classmethod
    def from_env(cls, mode: str = "client") -> "ZenohSettings":
        """Settings from the environment the launcher (or a user) prepared: ``ZENOH_CONFIG`` if set,
        else (for a client) the router :func:`find_router` picks."""
        if mode != "client":
            return cls(mode=mode, config_file=os.environ.get(CONFIG_ENV) or None)
        return client_settings_for()

    def build(self) -> zenoh.Config:
        return build_config(self)

    def where(self) -> str:
        """Where these settings connect, and why: for error messages."""
        if self.config_file:
            return f"the endpoints of the zenoh config file {self.config_file}"
        if self.router is not None and self.connect == [self.router.endpoint]:
            return self.router.describe()
        return ", ".join(self.connect) or "no endpoint"


def client_settings_for(router: str | None = None, config_file: str | None = None) -> ZenohSettings:
    """A client's settings: an explicit `router` wins; else a config file (`config_file`, else
    ``$ZENOH_CONFIG``) replaces the defaults; else the router :func:`find_router` picks."""
    if not router:
        config_file = config_file or os.environ.get(CONFIG_ENV) or None
        if config_file:
            return ZenohSettings(mode="client", config_file=config_file)
    choice = find_router(router)
    return ZenohSettings(mode="client", connect=[choice.endpoint], router=choice)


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


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a zenoh session (a context manager) for `settings`."""
    return zenoh.open(build_config(settings))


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
