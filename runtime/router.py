"""The embedded zenoh router, as its own process.

The launcher starts this first, so the launcher itself never holds a zenoh
runtime and every node it spawns (or respawns) is a fresh process. Run by hand
for a multi-host team: ``protege router --listen tcp/0.0.0.0:7447``.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import threading

from .node import PARENT_ENV, enable_stack_dumps
from .zconfig import DEFAULT_PORT, ZenohSettings, open_session, tcp_endpoint

log = logging.getLogger("protege.router")


def main(settings: ZenohSettings, stop: threading.Event | None = None) -> None:
    """Open a router with `settings` and keep it open until `stop` is set."""
    stop = stop or threading.Event()
    with open_session(settings) as session:
        where = ", ".join(settings.listen) or f"the endpoints of {settings.config_file}"
        log.info("router %s listening on %s", session.zid(), where)
        print(f"ready {where}", flush=True)
        stop.wait()
    log.info("router closed")


#: Seconds between checks that the launcher that started this router still lives.
PARENT_CHECK = 0.5
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent: int, stop: threading.Event) -> None:
    """End this router when its launcher dies, even by kill -9 (the launcher cannot clean up then): the
    kernel's parent-death signal where there is one, and a watch on the parent pid everywhere (it also
    covers the race of a parent dying before the signal was set)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        pass  # not Linux: the watch below does it

    def watch() -> None:
        while not stop.wait(PARENT_CHECK):
            if os.getppid() != parent:
                log.warning("launcher (pid %d) is gone; closing the router", parent)
                stop.set()

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def cli(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="protege router", description=__doc__)
    parser.add_argument("--listen", action="append", help=f"endpoint to listen on (default tcp/127.0.0.1:{DEFAULT_PORT})")
    parser.add_argument("--port", type=int, help="shorthand for --listen tcp/127.0.0.1:PORT")
    parser.add_argument("--zenoh-config", help="a zenoh config file; replaces the defaults")
    args = parser.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s %(levelname)s router: %(message)s")
    enable_stack_dumps()
    if args.listen:
        listen = args.listen
    elif args.zenoh_config and args.port is None:
        listen = []  # the config file says where to listen
    else:
        listen = [tcp_endpoint(args.port if args.port is not None else DEFAULT_PORT)]
    settings = ZenohSettings(mode="router", listen=listen, config_file=args.zenoh_config)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit():  # started by a launcher: no orphan router keeping the port
        die_with_parent(int(parent), stop)
    main(settings, stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
