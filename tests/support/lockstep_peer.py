"""A clock master or a lockstep member as its own process, reporting on stdout (for network-namespace tests).

master: publishes ticks in lockstep for the expected member and prints ``tick <n> <waiting>`` every 0.2 s;
member: follows the clock and prints ``gaps <n>`` every 0.2 s (the clock/gaps counter).
"""

from __future__ import annotations

import argparse
import sys
import time

from protege.runtime.clock import ClockMaster, ClockParams, LockstepParticipant
from protege.runtime.keys import Keys
from protege.runtime.node import Node
from protege.runtime.zconfig import ZenohSettings


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("role", choices=("master", "member"))
    parser.add_argument("--team", default="nettest")
    parser.add_argument("--seconds", type=float, default=120.0)
    args = parser.parse_args()
    params = ClockParams(ack_timeout=1.0, wait_report=1.0, gap_report=1.0)
    with Node("sim" if args.role == "master" else "member", keys=Keys(args.team),
              zenoh_settings=ZenohSettings.from_env()) as node:
        node.install_signal_handlers()
        end = time.monotonic() + args.seconds
        last_print = 0.0
        if args.role == "master":
            master = ClockMaster(node, params, expected={"member"})
            master.wait_for({"member"}, timeout=30)
            while not node.stopping and time.monotonic() < end:
                if master.ready():
                    master.publish_tick()
                node.spin_once(0.005)
                if time.monotonic() - last_print > 0.2:
                    last_print = time.monotonic()
                    print(f"tick {master.tick} {master.waiting or '-'}", flush=True)
        else:
            LockstepParticipant(node, params=params)
            while not node.stopping and time.monotonic() < end:
                node.spin_once(0.05)
                if time.monotonic() - last_print > 0.2:
                    last_print = time.monotonic()
                    print(f"gaps {node.counters.get('clock/gaps')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
