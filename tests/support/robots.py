"""Helpers for tests of robot nodes over zenoh: an adapter whose wire is a list, canned detections, routing."""

from __future__ import annotations

from protege.hardware.adapter import AdapterOperationError, HardwareAdapter
from protege.hardware.profiles import Actuation
from protege.runtime.messages import BallDetection, DetectionFrame, RobotDetection
from protege.runtime.node import Node, TypedPublisher

from conftest import wait_until


class RecordingAdapter(HardwareAdapter):
    """A real adapter subclass whose wire is a list; it can be told to fail every n-th send."""

    backend = "recording"

    def __init__(self, robot_id, body, *, clock=None, fail_every: int = 0):
        super().__init__(robot_id, body, clock=clock)
        self.wire: list[tuple[float, Actuation]] = []
        self.fail_every = fail_every
        self.sends = 0

    def _transmit(self, actuation, now):
        self.sends += 1
        if self.fail_every and self.sends % self.fail_every == 0:
            raise AdapterOperationError("transmitter unplugged")
        self.wire.append((now, actuation))

    def _shutdown(self):
        pass


def detections(t: float, me=(-0.15, 0.0, 0.0), ball=(0.0, 0.0), robot="twin") -> DetectionFrame:
    return DetectionFrame(seq=round(t * 30), t_capture=t, t_sent=t, camera="main",
                          robots=[RobotDetection(robot, 1, *me, 0.9, 0.0, 0.0)], balls=[BallDetection(*ball, 0.9)])


def collect(node: Node, key: str, kind, into: list) -> None:
    node.subscribe(key, kind, lambda m, k: into.append(m))


def routed(*publishers: TypedPublisher) -> bool:
    """Every publisher has a matching subscriber: what the test sends next reaches the other side."""
    return wait_until(lambda: all(p.matched() for p in publishers), 10)
