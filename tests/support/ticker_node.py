"""A minimal node for launcher tests: stays alive, publishes its heartbeat, can be told to fail."""

from __future__ import annotations

import argparse
import json
import sys
import time

from protege.runtime.keys import Keys
from protege.runtime.node import Node, configure_logging
from protege.runtime.zconfig import ZenohSettings


class _StuckDeclaration:
    """Stands for a zenoh declaration whose undeclare never returns (a teardown deadlock)."""

    def undeclare(self) -> None:
        while True:
            time.sleep(1.0)


def main(config: dict) -> int:
    configure_logging(config["node"])
    exit_after = config.get("exit_after")  # seconds, then exit with `exit_code`
    with Node(config["node"], keys=Keys(config["team"]), zenoh_settings=ZenohSettings.from_env(),
              heartbeat_period=0.2) as node:
        node.install_signal_handlers()
        if config.get("stuck_teardown"):
            node._declared.append(_StuckDeclaration())  # undeclared first as the node leaves its with block
        node.log.info("ticking")
        t0 = time.monotonic()
        while not node.stopping:
            node.spin_once(0.05)
            if exit_after is not None and time.monotonic() - t0 > exit_after:
                return int(config.get("exit_code", 0))
        report = config.get("stop_report")  # a node slow to close: is its router still there when it closes?
        if report:
            time.sleep(float(config.get("stop_delay", 0.0)))
            routers = [str(z) for z in node.session.info.routers_zid()]
            with open(report, "w") as f:
                json.dump({"routers": routers}, f)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", required=True)
    args = parser.parse_args()
    with open(args.config) as f:
        sys.exit(main(json.load(f)))
