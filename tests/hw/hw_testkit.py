"""Helpers shared by the hardware tests (the emulator in a child process, pacing, bounded
polling, the rig-under-test view). The serial benchmark uses ``EmulatorProcess`` too."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from controlcore.signals import Reading
from devkit.emulator import EmulatorProcess
from hw.base import BackendState, HardwareBackend
from hw.serial_rig import SerialRig
from hw.sim import SimRig

SERIAL_RATE_HZ = 500  # the serial path's loop rate in these tests (the issue asks >= 500 Hz)


# --- the emulator in its own process -----------------------------------------------------------
# One definition, shared with the serial benchmark (bench/ may not import tests/).


def wait_until(pred: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Bounded poll until ``pred()`` holds; fails with ``what`` on timeout."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.0005)


class paced:  # noqa: N801 - used like a generator function
    """Iterate cycle numbers on absolute deadlines (a late cycle skips, never bursts).

    ``max_late_s`` records how late the worst cycle started: the host's own scheduling
    jitter, which timing assertions add to their protocol bounds.
    """

    def __init__(self, period_s: float, n: int | None = None) -> None:
        self.period_s = period_s
        self.n = n
        self.max_late_s = 0.0

    def __iter__(self) -> Iterator[int]:
        period = self.period_s
        nxt = time.monotonic()
        k = 0
        while self.n is None or k < self.n:
            late = time.monotonic() - nxt
            if late > self.max_late_s:
                self.max_late_s = late
            yield k
            k += 1
            nxt += period
            now = time.monotonic()
            if now > nxt + period:
                nxt = now  # overloaded machine: do not replay missed cycles back to back
            elif nxt > now:
                time.sleep(nxt - now)


@dataclass
class RigUnderTest:
    """A backend plus a way to see what the device really applies (ground truth)."""

    kind: str
    backend: HardwareBackend
    period_s: float
    emu: EmulatorProcess | None = None

    def cycle(self) -> None:
        """Let one period pass: the virtual clock advances, a real one is waited for."""
        if isinstance(self.backend, SimRig):
            self.backend.advance(self.period_s)
        else:
            time.sleep(self.period_s)

    def device_torque(self) -> float:
        """The torque [N m] the device outputs right now, from the device's own state."""
        if isinstance(self.backend, SimRig):
            self.backend.advance(self.period_s)  # applied torque is known after a step
            return self.backend.applied_torque
        assert self.emu is not None
        seq = getattr(self.backend, "last_command_seq", None)
        status = self.emu.status()
        if seq is not None:
            # The control channel can overtake the pty: wait until the device has seen the
            # host's last COMMAND (by sequence number) before asking what it outputs.
            deadline = time.monotonic() + 2.0
            while status["cmd_seq"] != seq and time.monotonic() < deadline:
                time.sleep(0.0005)
                status = self.emu.status()
        return float(status["output_torque_nm"])

    def device_enabled(self) -> bool:
        if isinstance(self.backend, SimRig):
            return bool(self.backend._enabled)
        assert self.emu is not None
        return bool(self.emu.status()["enabled"])


# --- deterministic end to end: lockstep device + a stepped host clock ----------------------
class Lockstep:
    """The real driver and a real pty, with time made exact: the emulator ticks once per
    COMMAND (lockstep clock) and the driver's clock advances one period per ``step``. Each
    step waits, by event, for the device's answer or for proof that it was lost on the wire
    (corrupted or muted), so every outcome is deterministic."""

    def __init__(self, link: Path, rate_hz: int = SERIAL_RATE_HZ, **rig_kw: object) -> None:
        from hw.emulator import DeviceEmulator
        from hw.serial_rig import SerialRig, SteppedClock

        self.period_s = 1.0 / rate_hz
        self.clock = SteppedClock(1000.0)
        self.emu = DeviceEmulator(link, rate_hz=rate_hz, clock="lockstep")
        self.emu.start()
        self.rig = SerialRig(self.emu.port, rate_hz=rate_hz, clock=self.clock, **rig_kw)

    def _wire_losses(self) -> int:
        return self.emu.tx_corrupted + self.emu.tx_muted

    def step(self, torque: float) -> Reading:
        """One period: the clock moves, the host commands, the device samples, the host reads.

        (Read last: a real board's sample for this period is taken at its tick, before the
        host's read; in lockstep the tick is the answer to the command.)
        """
        self.clock.advance(self.period_s)
        losses = self._wire_losses()
        self.rig.write(torque)
        seq = self.rig.last_command_seq

        def outcome() -> str | None:
            # Under the emulator's lock: the device takes a COMMAND in and ticks (sends or
            # loses its SAMPLE) in one hold of it, so both are seen or neither.
            with self.emu.lock:
                if self._wire_losses() > losses:
                    return "lost"
                return "answered" if self.emu.core.cmd_seq == seq else None

        wait_until(lambda: outcome() is not None, 5.0, "the device to answer a COMMAND")
        if outcome() == "answered":
            wait_until(lambda: self.rig.wait_echo(0.0) is not None, 5.0, "its SAMPLE")
        return self.rig.read()

    def device_processed_last_command(self) -> None:
        seq = self.rig.last_command_seq
        wait_until(lambda: self.emu.core.cmd_seq == seq, 5.0, "the device to see the command")

    def close(self) -> None:
        self.rig.close()
        self.emu.stop()


class LossyLockstepRig(SerialRig):
    """A lockstep ``SerialRig`` whose ``advance`` also accepts a SAMPLE lost on the wire, so a
    virtual-time ``ControlLoop`` runs through a silenced or corrupting emulated board.

    ``advance`` moves the driver's clock one step, then waits, by event, for the device to
    answer the last COMMAND or for proof (the emulator's muted/corrupted counters, read under
    its lock) that the answer was lost, as ``Lockstep.step`` does. Clock first: the answer is
    the sample of the tick one period after the command, so it arrives (is dated) at that
    tick, and a fresh reading is 0 s old when the loop reads it.
    """

    def __init__(self, emu: Any, **kw: Any) -> None:
        super().__init__(emu.port, lockstep=True, **kw)
        self.emu = emu
        self._losses = 0

    def _wire_losses(self) -> int:
        return int(self.emu.tx_corrupted + self.emu.tx_muted)

    def _do_write(self, torque_nm: float) -> None:
        with self.emu.lock:
            self._losses = self._wire_losses()
        super()._do_write(torque_nm)

    def advance(self, dt: float) -> None:
        self._clock.advance(dt)  # type: ignore[attr-defined]
        seq = self.last_command_seq
        if self.state is BackendState.ACTIVE and seq is not None:

            def outcome() -> str | None:
                with self.emu.lock:
                    if self._wire_losses() > self._losses:
                        return "lost"
                    return "answered" if self.emu.core.cmd_seq == seq else None

            wait_until(lambda: outcome() is not None, 5.0, "the device to answer a COMMAND")
            if outcome() == "answered":
                wait_until(lambda: self.wait_echo(0.0) is not None, 5.0, "its SAMPLE")


# --- realtime tests on a shared machine ------------------------------------------------------
@dataclass
class Timing:
    """How well the machine kept time during a realtime test [s]."""

    host_late_s: float  # worst start delay of the host's paced cycles
    device_late_s: float  # worst lateness of the emulator's ticks
    delivery_excess_s: float  # worst delay of a newest sample above the link's best case

    @classmethod
    def measure(cls, pacer: paced, emu: EmulatorProcess, rig: object) -> Timing:
        st = emu.status()
        return cls(
            pacer.max_late_s,
            float(st["max_tick_lateness_s"]),
            float(rig.link_stats["delay_excess_max_s"]),  # type: ignore[attr-defined]
        )

    def quiet(self, period_s: float) -> bool:
        """The premise of every realtime bound: no party more than half a period late."""
        return max(self.host_late_s, self.device_late_s, self.delivery_excess_s) <= 0.5 * period_s

    def __str__(self) -> str:
        return (
            f"host cycles up to {self.host_late_s * 1e3:.1f} ms late, device ticks up to "
            f"{self.device_late_s * 1e3:.1f} ms, samples delivered up to "
            f"{self.delivery_excess_s * 1e3:.1f} ms late"
        )


def realtime(
    attempt: Callable[[], tuple[list[str], Timing]], period_s: float, tries: int = 3
) -> None:
    """Run a realtime test whose *timing* checks presuppose a machine that keeps time.

    ``attempt`` asserts its invariants directly (those always count) and returns its timing
    failures with the measured ``Timing``. A timing failure on a quiet run fails the test;
    on a run where the machine itself was late it retries, and after ``tries`` late runs the
    test is skipped with the measurements (never silently passed).
    """
    last: tuple[list[str], Timing] | None = None
    for _ in range(tries):
        failures, timing = attempt()
        if not failures:
            return
        if timing.quiet(period_s):
            pytest.fail("; ".join(failures) + f" (on a quiet run: {timing})")
        last = (failures, timing)
    assert last is not None
    pytest.skip(
        f"machine too loaded for real-time bounds in {tries} runs ({last[1]}); "
        f"unjudged: {'; '.join(last[0])}"
    )
