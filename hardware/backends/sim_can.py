"""``sim-can``: the robot's CAN frames travel over zenoh to a simulated motor controller in the sim node.

Robot side: :class:`SimCANAdapter` (a :class:`CanAdapter` on a
:class:`ZenohCanBus` for ``<team>/<robot>``). Sim side:
:class:`SimCANControllerHost`, which puts one :class:`MotorControllerSim` on
the other end of each robot's bus and turns frames into actuations once per
sim step. python-can's logger can listen in on either end.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import can
import zenoh

from ...runtime.keys import DEFAULT_ROOT
from .. import can_protocol as cp
from ..adapter import AdapterInitError, Clock, split_options
from ..profiles import Actuation, BodyProfile
from .can_adapter import CanAdapter, CanAdapterParams
from .zenoh_can import ZenohCanBus


@dataclass(frozen=True)
class SimCANParams(CanAdapterParams):
    """sim-can adapter settings (plus the common CAN ones)."""

    team: str = "default"  # team whose key space carries the frames (protege/<team>/robot/<id>/can)
    router: str = ""  # zenoh router endpoint; "" = find it (ZENOH_CONFIG, PROTEGE_ROUTER, newest run, loopback:7447)
    root: str = DEFAULT_ROOT  # key root


class SimCANAdapter(CanAdapter):
    """CAN over zenoh to the simulated motor controller of one robot."""

    backend = "sim-can"
    node_options = frozenset({"session", "team"})  # its wire is carried over the node's zenoh session
    params_type = SimCANParams  # its options, checked when a team file is loaded

    def __init__(self, robot_id: str, profile: BodyProfile, *, clock: Clock | None = None,
                 session: zenoh.Session | None = None, params: SimCANParams | None = None, **options: Any) -> None:
        params = params or split_options(SimCANParams, options, self.backend)
        try:
            bus = ZenohCanBus(f"{params.team}/{robot_id}", router=params.router or None, session=session,
                              root=params.root)
        except can.CanInitializationError as exc:
            raise AdapterInitError(f"sim-can adapter of {robot_id}: {exc}") from exc
        super().__init__(robot_id, profile, bus=bus, params=params, clock=clock)


class SimCANControllerHost:
    """The sim node's side of sim-can: one simulated motor controller per CAN robot.

    Usage in the sim node::

        host = SimCANControllerHost({"tank": profile("tank")})
        host.attach(node)                       # after the node is open
        ...each physics step:  for robot, act in host.step(t).items(): world.command(robot, act)
        ...optionally:         host.report_wheels("tank", lpos, lvel, rpos, rvel)
        host.close()
    """

    def __init__(self, robots: Mapping[str, BodyProfile], *, params: cp.MotorControllerParams | None = None,
                 can_nodes: Mapping[str, int] | None = None) -> None:
        self.params = params or cp.MotorControllerParams()
        nodes = dict(can_nodes or {})
        self.controllers: dict[str, cp.MotorControllerSim] = {
            robot: cp.MotorControllerSim(prof, nodes.get(robot, 0), self.params) for robot, prof in robots.items()}
        self._buses: dict[str, can.BusABC] = {}

    def attach(self, node: Any) -> None:
        """Open each robot's CAN bus on the node's zenoh session (a protege Node, opened)."""
        self.attach_session(node.session, node.keys.team, node.keys.root)

    def attach_session(self, session: zenoh.Session, team: str, root: str = DEFAULT_ROOT) -> None:
        for robot in self.controllers:
            self._buses[robot] = ZenohCanBus(f"{team}/{robot}", session=session, root=root)

    def attach_buses(self, buses: Mapping[str, can.BusABC]) -> None:
        """Use given python-can buses instead (e.g. python-can's virtual bus in tests)."""
        self._buses.update(buses)

    @property
    def actuations(self) -> dict[str, Actuation | None]:
        return {robot: c.actuation for robot, c in self.controllers.items()}

    def step(self, t: float) -> dict[str, Actuation]:
        """Apply every frame that arrived, run watchdogs, send feedback; return the robots whose actuation changed."""
        changes: dict[str, Actuation] = {}
        for robot, controller in self.controllers.items():
            bus = self._buses.get(robot)
            if bus is None:
                continue
            while (msg := bus.recv(timeout=0.0)) is not None:
                change = controller.handle_frame(msg, t)
                if change is not None:
                    changes[robot] = change
            result = controller.poll(t)
            if result.actuation is not None:
                changes[robot] = result.actuation
            for frame in result.frames:
                try:
                    bus.send(frame)
                except can.CanError:
                    pass  # feedback is best effort; the next cycle sends fresh values
        return changes

    def report_wheels(self, robot: str, left_pos: float, left_vel: float, right_pos: float, right_vel: float) -> None:
        self.controllers[robot].report_wheels(left_pos, left_vel, right_pos, right_vel)

    def stats(self) -> dict[str, dict[str, int]]:
        """Per robot: the controller's frame counters, plus the bus' dropped (malformed) and overflowed samples."""
        out = {}
        for robot, c in self.controllers.items():
            bus = self._buses.get(robot)
            out[robot] = {**c.stats.as_dict(), "bus_dropped": getattr(bus, "dropped", 0),
                          "bus_overflows": getattr(bus, "overflows", 0)}
        return out

    def close(self) -> None:
        for bus in self._buses.values():
            bus.shutdown()
        self._buses.clear()
