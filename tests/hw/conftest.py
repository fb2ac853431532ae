"""Fixtures for the hardware tests: one emulator process per test module, rigs per test.

The serial backend is tested end to end: a real pty (``hw.emulator`` in its own process, so
its timing does not share the test's GIL), real pyserial, the real protocol. Between tests the
emulator is reset (switches off, board rebooted, arm at rest). The emulator spins at 1 kHz
(about half a core), so it lives only as long as the module that uses it: left running for
the session it would take that CPU from every real-time test after tests/hw.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from hw_testkit import SERIAL_RATE_HZ, EmulatorProcess, RigUnderTest

from hw.serial_rig import SerialRig
from hw.sim import SimRig


@pytest.fixture(scope="module")
def emulator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatorProcess]:
    link = tmp_path_factory.mktemp("emu") / "flexlink0"
    emu = EmulatorProcess(link, rate_hz=1000)
    try:
        yield emu
    finally:
        emu.close()


@pytest.fixture
def emu(emulator: EmulatorProcess) -> Iterator[EmulatorProcess]:
    """The module's emulator, reset before and after the test."""
    assert emulator.command("reset")["ok"]
    yield emulator
    emulator.command("reset")


@pytest.fixture(params=["sim", "serial"])
def rig(request: pytest.FixtureRequest) -> Iterator[RigUnderTest]:
    """Every backend, unconfigured; closed after the test."""
    if request.param == "sim":
        r = RigUnderTest("sim", SimRig(clock="virtual"), 1e-3)
    else:
        emu = request.getfixturevalue("emu")
        r = RigUnderTest("serial", SerialRig(emu.port, rate_hz=1000), 1e-3, emu)
    try:
        yield r
    finally:
        r.backend.close()


@pytest.fixture
def serial_rig(emu: EmulatorProcess) -> Iterator[SerialRig]:
    """A serial backend at the serial test rate against the reset emulator, unconfigured."""
    rig = SerialRig(emu.port, rate_hz=SERIAL_RATE_HZ)
    try:
        yield rig
    finally:
        rig.close()
