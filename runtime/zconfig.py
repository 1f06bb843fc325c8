"""The one place that builds zenoh configurations.

Default topology on one machine: the launcher opens a router on
``tcp/127.0.0.1:<port>``; every node is a client that connects to it. Multicast
scouting is always off unless a user's own config file turns it on. A user's
config file (``--zenoh-config`` or the ``ZENOH_CONFIG`` environment variable)
replaces the default entirely, for multi-host deployments.
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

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

    @classmethod
    def from_env(cls, mode: str = "client") -> "ZenohSettings":
        """Settings from the environment the launcher (or a user) prepared."""
        cfg = os.environ.get(CONFIG_ENV) or None
        router = os.environ.get(ROUTER_ENV)
        return cls(mode=mode, connect=[router] if router else [], config_file=cfg)

    def build(self) -> zenoh.Config:
        return build_config(self)


def default_router_endpoint() -> str:
    """The router a tool should reach: $PROTEGE_ROUTER, else the newest launched run's, else loopback:7447."""
    if os.environ.get(ROUTER_ENV):
        return os.environ[ROUTER_ENV]
    if LATEST_ENDPOINT_FILE.is_file():
        return LATEST_ENDPOINT_FILE.read_text().strip()
    return tcp_endpoint(DEFAULT_PORT)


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
