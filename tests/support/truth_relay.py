"""A stand-in for the vision server in launcher tests: relays truth/world as detection frames, in lockstep.

Why: a test about restarts needs robots that see, not the cost of rendering and detecting; the relay is a
lockstep member under the vision node's name, so the sim waits for it like for the real one.
"""

from __future__ import annotations

import argparse
import json
import sys

from protege.runtime.clock import LockstepParticipant
from protege.runtime.keys import Keys
from protege.runtime.messages import BallDetection, DetectionFrame, RobotDetection, Truth
from protege.runtime.node import Node, configure_logging
from protege.runtime.zconfig import ZenohSettings


def main(config: dict) -> int:
    configure_logging(config["node"])
    keys = Keys(config["team"])
    with Node(config["node"], keys=keys, zenoh_settings=ZenohSettings.from_env()) as node:
        node.install_signal_handlers()
        out = node.publisher(keys.detections("main"), DetectionFrame, express=True)

        def relay(truth: Truth, _key: str) -> None:
            robots = [RobotDetection(r.id, 0, r.x, r.y, r.theta, 1.0, 0.0, 0.0) for r in truth.robots]
            out.put(DetectionFrame(seq=truth.tick, t_capture=truth.t, t_sent=truth.t, camera="main", robots=robots,
                                   balls=[BallDetection(truth.ball_x, truth.ball_y, 1.0)]))

        node.subscribe(keys.truth("world"), Truth, relay)
        node.participant = LockstepParticipant(node)
        node.spin()
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--config", required=True)
    with open(parser.parse_args().config) as f:
        sys.exit(main(json.load(f)))
