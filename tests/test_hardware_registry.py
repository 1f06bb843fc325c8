"""Adapter registry: names, entry points, lazy loading and the typed errors of opening an adapter."""

from __future__ import annotations


import pytest
from support.dists import fake_distribution

from protege.hardware import adapter as hw
from protege.hardware.adapter import (AdapterError, AdapterInitError, AdapterUnavailableError, adapter_class,
                                      known_backends, make_adapter)
from protege.hardware.profiles import STOP, MotorCommand, profile


def test_unknown_name_lists_the_known_ones():
    with pytest.raises(AdapterUnavailableError) as err:
        make_adapter("carrier-pigeon", "r1", profile("wheeled"))
    for name in ("sim-ir", "sim-can", "socketcan", "serial-ir"):
        assert name in str(err.value)
    assert isinstance(err.value, AdapterError)


def test_builtins_load_lazily_and_are_adapters():
    for name in hw.BACKENDS:
        cls = adapter_class(name)
        assert issubclass(cls, hw.HardwareAdapter) and cls.backend == name


def test_entry_point_backend_is_found_and_opened(tmp_path, monkeypatch):
    fake_distribution(tmp_path, """
        [protege.adapters]
        loopback = fake_loopback_adapter:LoopbackAdapter
        broken = no_such_module_anywhere:Nothing
        notanadapter = fake_loopback_adapter:NotAnAdapter
    """, """
        from protege.hardware.adapter import HardwareAdapter

        class LoopbackAdapter(HardwareAdapter):
            backend = "loopback"
            def __init__(self, robot_id, profile, *, clock=None, **options):
                super().__init__(robot_id, profile, clock=clock)
                self.wire = []
            def _transmit(self, actuation, now):
                self.wire.append(actuation)
            def _shutdown(self):
                pass

        class NotAnAdapter:
            pass
    """, "fake_loopback_adapter")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert known_backends()["loopback"] == "fake_loopback_adapter:LoopbackAdapter"
    t = [0.0]
    with make_adapter("loopback", "r1", profile("wheeled"), clock=lambda: t[0]) as adapter:
        adapter.execute("forward")
        t[0] = 0.29
        adapter.poll()
        assert adapter.wire == [profile("wheeled").primitive("forward").command]
        t[0] = 0.30
        adapter.poll()
        assert adapter.wire[-1] == STOP
        adapter.send(MotorCommand(0.1, 0.1))
    assert adapter.wire[-1] == STOP  # close stopped the motors
    with pytest.raises(AdapterUnavailableError, match="cannot be imported"):
        adapter_class("broken")
    with pytest.raises(AdapterUnavailableError, match="not a HardwareAdapter"):
        adapter_class("notanadapter")


def test_unknown_option_lists_the_backend_options():
    with pytest.raises(AdapterInitError) as err:
        make_adapter("socketcan", "r1", profile("wheeled"), interface="virtual", chanel="x")
    assert "chanel" in str(err.value) and "channel" in str(err.value) and "keepalive_period" in str(err.value)


def test_missing_wires_give_typed_errors(unreachable_router, tmp_path):
    with pytest.raises(AdapterInitError, match="router"):
        make_adapter("sim-can", "r1", profile("wheeled"))
    with pytest.raises(AdapterInitError, match="router"):
        make_adapter("sim-ir", "r1", profile("wheeled"))
    with pytest.raises(AdapterUnavailableError):
        make_adapter("socketcan", "r1", profile("wheeled"), interface="no-such-can-interface")
    with pytest.raises(AdapterInitError, match="cannot open"):
        make_adapter("serial-ir", "r1", profile("wheeled"), device=str(tmp_path / "ttyNONE"))
    regular_file = tmp_path / "not-a-tty"
    regular_file.write_bytes(b"")
    with pytest.raises(AdapterInitError, match="not a serial port"):
        make_adapter("serial-ir", "r1", profile("wheeled"), device=str(regular_file))
    with pytest.raises(AdapterInitError, match="channel"):
        make_adapter("serial-ir", "r1", profile("wheeled"), device=str(regular_file), channel=9)


def test_unknown_primitive_error_message():
    err = hw.UnknownPrimitiveError("tank", "fly", ["backward", "forward"])
    assert str(err) == "tank body has no primitive 'fly'; its primitives are: backward, forward"
    assert isinstance(err, LookupError)
