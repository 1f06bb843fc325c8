"""``socketcan``: real CAN through python-can, same frames as sim-can.

Any python-can interface works (``interface`` option): ``socketcan`` on Linux
(``can0`` after ``ip link set can0 up type can bitrate 500000``), ``pcan``,
``slcan``..., or ``virtual`` for tests, where a :class:`MotorControllerSim`
sits on the other end of the virtual channel.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import can

from ..adapter import AdapterInitError, AdapterUnavailableError, Clock, split_options
from ..profiles import BodyProfile
from .can_adapter import CanAdapter, CanAdapterParams


@dataclass(frozen=True)
class SocketCANParams(CanAdapterParams):
    """Real-CAN adapter settings (plus the common CAN ones)."""

    interface: str = "socketcan"  # python-can interface name
    channel: str = "can0"  # interface channel (socketcan: the network device)
    bitrate: int = 0  # bit/s; 0 = leave the interface's configured rate alone
    bus_options: Mapping[str, Any] = field(default_factory=dict)  # extra python-can Bus keyword arguments


def missing_device_fix(params: SocketCANParams, exc: BaseException) -> str:
    """How to get the CAN device a socketcan bus could not open ("" when the error is not a missing device)."""
    import errno

    code = getattr(exc, "errno", None)
    if params.interface != "socketcan" or code not in (errno.ENODEV, errno.EAFNOSUPPORT, errno.ENXIO):
        return ""
    dev = params.channel
    real = f"`sudo ip link set {dev} up type can bitrate 500000` for a real interface"
    virtual = (f"`sudo modprobe vcan && sudo ip link add dev {dev} type vcan && sudo ip link set {dev} up` for a "
               f"virtual one, or adapter_options = {{ interface = \"virtual\" }} for a test without the kernel")
    if code == errno.EAFNOSUPPORT:
        return f"this kernel (or container) has no SocketCAN: `sudo modprobe can` then {real}; {virtual}"
    return f"there is no CAN device {dev!r}: {real}; {virtual}"


class SocketCANAdapter(CanAdapter):
    backend = "socketcan"
    params_type = SocketCANParams  # its options, checked when a team file is loaded

    def __init__(self, robot_id: str, profile: BodyProfile, *, clock: Clock | None = None,
                 params: SocketCANParams | None = None, **options: Any) -> None:
        params = params or split_options(SocketCANParams, options, self.backend)
        kwargs: dict[str, Any] = dict(params.bus_options)
        if params.bitrate:
            kwargs["bitrate"] = params.bitrate
        try:
            bus = can.Bus(interface=params.interface, channel=params.channel, **kwargs)
        except (can.CanInterfaceNotImplementedError, NotImplementedError) as exc:
            raise AdapterUnavailableError(f"CAN interface {params.interface!r} is not available here: {exc}") from exc
        except (can.CanError, OSError, ValueError) as exc:
            fix = missing_device_fix(params, exc)
            if fix:  # no such device here: a restart would fail the same way
                raise AdapterUnavailableError(f"cannot open CAN {params.interface}:{params.channel} for {robot_id}: "
                                              f"{exc}; {fix}") from exc
            raise AdapterInitError(f"cannot open CAN {params.interface}:{params.channel} for {robot_id}: {exc}") \
                from exc
        super().__init__(robot_id, profile, bus=bus, params=params, clock=clock)
