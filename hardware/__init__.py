"""Hardware: the adapter interface and registry, body profiles, and the IR and CAN wire encodings.

A robot process opens its adapter by name (the team file's ``adapter``)::

    from protege.hardware import make_adapter, profile
    adapter = make_adapter("sim-can", "tank", profile("tank"), team="demo")
    adapter.execute("forward"); node.every(0.01, adapter.poll)

Backends live in :mod:`protege.hardware.backends` and are imported only when used.
"""

from .adapter import (BACKENDS, AdapterError, AdapterInitError, AdapterOperationError, AdapterStatus,
                      AdapterTimeoutError, AdapterUnavailableError, CommandReceipt, HardwareAdapter,
                      InvalidCommandError, UnknownPrimitiveError, adapter_class, known_backends, make_adapter)
from .profiles import PROFILES, STOP, ActionCommand, Actuation, BodyProfile, MotorCommand, Primitive, profile

__all__ = [
    "BACKENDS", "AdapterError", "AdapterInitError", "AdapterOperationError", "AdapterStatus", "AdapterTimeoutError",
    "AdapterUnavailableError", "CommandReceipt", "HardwareAdapter", "InvalidCommandError", "UnknownPrimitiveError",
    "adapter_class", "known_backends", "make_adapter", "PROFILES", "STOP", "ActionCommand", "Actuation",
    "BodyProfile", "MotorCommand", "Primitive", "profile",
]
