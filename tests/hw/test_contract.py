"""One contract, every backend: the sim rig and the serial driver (through the emulator).

Lifecycle order (configure → activate → deactivate → error), capabilities, readings, the safe
command on deactivate/close, and recovery — the same assertions for both, with the device's
own view of its output (the sim's applied torque, the emulator's output register) as truth.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hw_testkit import RigUnderTest

from controlcore.params import FlexLinkParams
from controlcore.signals import DeviceStatus, Reading
from hw import backend_kinds, make_backend
from hw.base import BackendError, BackendState, BackendStateError
from hw.serial_rig import SerialRig
from hw.sim import SimRig

PAPER = FlexLinkParams.paper()


def test_registry_builds_every_kind(emulator) -> None:
    assert set(backend_kinds()) == {"sim", "serial"}
    sim = make_backend("sim", clock="virtual", actuator={"backlash_rad": 0.01})
    assert isinstance(sim, SimRig) and sim.actuator.backlash_rad == 0.01
    ser = make_backend("serial", port=emulator.port, rate_hz=500)
    assert isinstance(ser, SerialRig) and ser.rate_hz == 500
    with pytest.raises(ValueError, match="unknown backend"):
        make_backend("quantum")
    with pytest.raises(ValueError, match="port"):
        make_backend("serial")
    with pytest.raises(ValueError, match="bad options"):
        make_backend("sim", warp_drive=True)


def test_nothing_works_before_configure(rig: RigUnderTest) -> None:
    b = rig.backend
    assert b.state is BackendState.UNCONFIGURED
    with pytest.raises(BackendStateError):
        b.read()
    with pytest.raises(BackendStateError):
        b.write(0.0)
    with pytest.raises(BackendStateError):
        b.activate()
    with pytest.raises(BackendStateError):
        _ = b.capabilities
    b.deactivate()  # a no-op outside ACTIVE
    assert b.state is BackendState.UNCONFIGURED


def test_capabilities_describe_the_rig(rig: RigUnderTest) -> None:
    caps = rig.backend.configure()
    assert caps is rig.backend.capabilities
    assert caps.name == rig.kind
    assert caps.n_gauges == 3
    # The serial path carries positions as float32: equal to ~1e-7 m.
    np.testing.assert_allclose(caps.gauge_positions_m, PAPER.gauge_positions, atol=1e-6)
    assert caps.encoder_counts_per_rev == PAPER.encoder_counts_per_rev
    assert caps.torque_limit_nm == pytest.approx(PAPER.torque_limit)
    assert 1.0 / rig.period_s in caps.rates_hz
    assert caps.realtime is (rig.kind == "serial")
    json.dumps(caps.to_dict())  # the server sends it as JSON


def test_lifecycle_order_is_enforced(rig: RigUnderTest) -> None:
    b = rig.backend
    b.configure()
    assert b.state is BackendState.INACTIVE
    assert isinstance(b.read(), Reading)  # reads are allowed once configured
    with pytest.raises(BackendStateError):
        b.write(0.1)  # writes only while ACTIVE
    with pytest.raises(BackendStateError):
        b.configure()  # already configured
    b.activate()
    assert b.state is BackendState.ACTIVE
    with pytest.raises(BackendStateError):
        b.activate()
    b.write(0.1)
    b.deactivate()
    assert b.state is BackendState.INACTIVE
    with pytest.raises(BackendStateError):
        b.write(0.1)
    b.close()
    assert b.state is BackendState.UNCONFIGURED
    with pytest.raises(BackendStateError):
        b.read()


def test_readings_are_sensor_values_in_si(rig: RigUnderTest) -> None:
    b = rig.backend
    b.configure()
    r0 = b.read()
    assert r0.strains.shape == (3,) and r0.gauge_volts.shape == (3,)
    assert r0.hub_angle == pytest.approx(r0.encoder_counts * 2 * math.pi / 4096)
    # At rest: no strain beyond one ADC code, amplifier off.
    lsb = 2 * PAPER.adc_range / 2**PAPER.adc_bits
    assert np.all(np.abs(r0.gauge_volts) <= lsb)
    assert not r0.status & DeviceStatus.AMP_ENABLED
    b.activate()
    for _ in range(5):
        b.write(0.2)
        rig.cycle()
    r1 = b.read()
    assert r1.status & DeviceStatus.AMP_ENABLED
    assert not r1.status & (DeviceStatus.STALE | DeviceStatus.DEVICE_FAULT)
    assert r1.seq > r0.seq and r1.t > r0.t


def test_commanded_torque_reaches_the_device_clamped(rig: RigUnderTest) -> None:
    b = rig.backend
    b.configure()
    b.activate()
    b.write(1.25)
    assert rig.device_torque() == pytest.approx(1.25)  # exactly representable in float32
    b.write(50.0)  # beyond the amplifier: clamped to the limit, not refused
    assert rig.device_torque() == pytest.approx(PAPER.torque_limit)
    with pytest.raises(ValueError, match="finite"):
        b.write(math.nan)
    assert b.state is BackendState.ACTIVE  # a refused value is not a device failure
    b.deactivate()


def test_deactivate_writes_the_safe_command(rig: RigUnderTest) -> None:
    b = rig.backend
    b.configure()
    b.activate()
    b.write(-0.8)
    assert rig.device_torque() == pytest.approx(-0.8)
    b.deactivate()
    assert rig.device_torque() == 0.0
    assert not rig.device_enabled()
    assert not b.read().status & DeviceStatus.AMP_ENABLED


def test_close_leaves_the_device_safe_and_configure_works_again(rig: RigUnderTest) -> None:
    b = rig.backend
    b.configure()
    b.activate()
    b.write(0.6)
    assert rig.device_torque() == pytest.approx(0.6)
    b.close()
    assert b.state is BackendState.UNCONFIGURED
    assert rig.device_torque() == 0.0
    b.close()  # idempotent
    caps = b.configure()
    assert caps.n_gauges == 3
    b.activate()
    b.write(0.3)
    assert rig.device_torque() == pytest.approx(0.3)
    b.deactivate()


def test_configure_recovers_from_error(rig: RigUnderTest) -> None:
    """A failure moves the backend to ERROR (safe command written); configure() recovers."""
    b = rig.backend
    b.configure()
    b.activate()
    b.write(0.4)
    b._fail(BackendError("injected"))  # what any failing call does
    assert b.state is BackendState.ERROR and "injected" in b.last_error
    assert rig.device_torque() == 0.0
    with pytest.raises(BackendStateError):
        b.write(0.4)
    b.configure()
    assert b.state is BackendState.INACTIVE and b.last_error == ""


def test_contract_lives_in_controlcore_and_hw_reexports_it() -> None:
    import controlcore.backend as cb
    import hw.base as hb

    for name in cb.__all__:
        assert getattr(hb, name) is getattr(cb, name)
    assert SimRig(clock="virtual").configure().transport_delay_s >= 0.0
    with pytest.raises(ValueError, match="transport_delay_s"):
        cb.Capabilities(
            name="x",
            n_gauges=0,
            gauge_positions_m=(),
            encoder_counts_per_rev=4096,
            torque_limit_nm=5.0,
            rates_hz=(1000.0,),
            realtime=False,
            transport_delay_s=-1e-3,
        )
