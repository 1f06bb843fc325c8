"""The embedded zenoh router, as its own process.

The launcher starts this first, so the launcher itself never holds a zenoh
runtime and every node it spawns (or respawns) is a fresh process. Run by hand
for a multi-host team: ``protege router --listen tcp/0.0.0.0:7447``.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading

from .lifeline import end_with_parent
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
    if parent.isdigit():  # started by a launcher: no orphan router keeping the port, even after its kill -9

        def gone() -> None:
            log.warning("launcher (pid %s) is gone; closing the router", parent)
            stop.set()

        end_with_parent(int(parent), signal.SIGTERM, gone, stop=stop)
    main(settings, stop)
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
