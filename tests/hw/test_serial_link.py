"""Fault injection through the emulator: the serial driver under silence, corruption, latency,
a cable pull and a stalled host. Real pty, real pyserial, the device in its own process.

Timing assertions carry a scheduling slack (this machine is shared); the slack is stated
beside each bound and is small against the quantity tested.
"""

from __future__ import annotations

import math
import os
import time
import tty
from collections.abc import Callable

import pytest
from hw_testkit import (
    SERIAL_RATE_HZ,
    EmulatorProcess,
    Timing,
    paced,
    realtime,
    wait_until,
)

from controlcore.signals import DeviceStatus
from hw.base import BackendError, BackendState, DeviceLostError
from hw.serial_rig import LINK_STAT_KEYS, SerialRig

SLACK_S = 0.003  # [s] OS scheduling allowance on top of protocol bounds


def device_time_on_host_clock(status: dict, t_us: int) -> float:
    """A device timestamp [µs] as time.monotonic() of this process (same clock, same host)."""
    return status["clock_origin_s"] + t_us * 1e-6


def start(rig: SerialRig, cycles: int = 50, torque: float = 0.1) -> None:
    rig.configure()
    rig.activate()
    for _ in paced(rig.period_s, cycles):
        rig.read()
        rig.write(torque)


def hold(rig: SerialRig, emu: EmulatorProcess, torque: float) -> None:
    """Cycle until the device outputs ``torque`` (a stale read on a loaded machine zeroes it)."""
    for _ in paced(rig.period_s, 500):
        rig.read()
        if not emu.status()["enabled"]:  # a host stall > 50 ms tripped the watchdog: re-arm
            rig.deactivate()
            rig.activate()
        rig.write(torque)
        if emu.status()["output_torque_nm"] == pytest.approx(torque):
            return
    raise AssertionError(f"the device never applied {torque} N m")


def test_a_healthy_link_counts_nothing_bad(serial_rig: SerialRig) -> None:
    start(serial_rig, cycles=250)
    stats = serial_rig.link_stats
    assert set(LINK_STAT_KEYS) <= set(stats)
    assert stats["crc_errors"] == stats["framing_errors"] == stats["lost"] == 0
    assert stats["samples"] >= 200  # 0.5 s at 500 Hz, plus the handshake's
    assert stats["commands_sent"] >= 250
    # COMMAND → first SAMPLE echoing it: measured, finite, well under the 50 ms watchdog.
    assert 0 < stats["rtt_last_s"] < 0.05


def realtime_on_a_fresh_rig(
    emu: EmulatorProcess, run: Callable[[SerialRig, EmulatorProcess], tuple[list[str], Timing]]
) -> None:
    """``realtime`` over ``run(rig, emu)``, each try on a reset board and a new rig."""

    def attempt() -> tuple[list[str], Timing]:
        emu.command("reset")
        rig = SerialRig(emu.port, rate_hz=SERIAL_RATE_HZ)
        try:
            return run(rig, emu)
        finally:
            rig.close()

    realtime(attempt, 1.0 / SERIAL_RATE_HZ)


def test_silence_is_ridden_through_then_flagged_past_the_bound_and_zeroes_the_device(
    emu: EmulatorProcess,
) -> None:
    """Real time; the exact period-by-period version is in test_serial_lockstep.py."""

    realtime_on_a_fresh_rig(emu, silence_run)


def silence_run(rig: SerialRig, emu: EmulatorProcess) -> tuple[list[str], Timing]:
    period = rig.period_s
    start(rig, torque=0.2)
    hold(rig, emu, 0.2)
    last_seq = rig.read().seq
    last_fresh_t, flagged_t, repeats, last_repeat_t = time.monotonic(), None, 0, None
    silence = emu.command("silence on")
    pacer = paced(period, 200)
    for _ in pacer:
        now = time.monotonic()
        r = rig.read()
        if r.status & DeviceStatus.STALE:
            flagged_t = now
            break
        if r.seq != last_seq:
            last_fresh_t, last_seq, repeats = now, r.seq, 0
        else:
            repeats += 1
            last_repeat_t = now
        rig.write(0.2)
    # Invariants: the silence is noticed, the device ends at zero torque, writes are
    # suppressed, and a link that stays silent is a lost device that reconfigures cleanly.
    assert flagged_t is not None
    # Eventually zero (the bound on *when* is checked below in device time): 5 s of wall clock
    # covers an emulator process starved on a loaded machine.
    wait_until(lambda: emu.status()["output_torque_nm"] == 0.0, 5.0, "zero torque")
    st = emu.status()
    zero_t = device_time_on_host_clock(st, st["last_output_change_us"])
    assert zero_t >= device_time_on_host_clock(st, silence["silent_since_us"])
    rig.write(0.3)  # a controller that ignores the flag still cannot push torque
    assert rig.link_stats["writes_suppressed"] >= 1
    timing = Timing.measure(pacer, emu, rig)
    transit = max(period, rig.link_stats["rtt_max_s"])
    with pytest.raises(DeviceLostError, match="silent"):
        for _ in paced(period, 200):
            rig.read()
    assert rig.state is BackendState.ERROR
    emu.command("silence off")
    rig.configure()
    assert not rig.read().status & DeviceStatus.STALE
    # Timing: a late or lost frame is ridden through (the repeated sample is returned
    # unflagged) until the newest sample is older than stale_after_s (20 ms: FAULT-worthy,
    # STALE is in UNUSABLE_STATUS). So unflagged repeats ran only within that time of the last
    # fresh read, and the flag came within one period more (the next read) of it; the device
    # applied the safe command on receipt.
    failures = []
    if last_repeat_t is not None and last_repeat_t - last_fresh_t > rig.stale_after_s + SLACK_S:
        failures.append(
            f"{repeats} unflagged repeats, the last "
            f"{(last_repeat_t - last_fresh_t) * 1e3:.1f} ms after the last fresh sample"
        )
    if flagged_t - last_fresh_t > rig.stale_after_s + period + SLACK_S:
        failures.append(f"flagged {(flagged_t - last_fresh_t) * 1e3:.1f} ms after the last sample")
    if repeats < round(rig.stale_after_s / period) - 2:  # ridden through, not flagged at once
        failures.append(f"only {repeats} repeats ridden through before the flag")
    if zero_t - flagged_t > transit + SLACK_S:
        failures.append(f"device zero {(zero_t - flagged_t) * 1e3:.1f} ms after the flag")
    return failures, timing


def test_corrupted_frames_are_rejected_counted_and_reading_continues(
    emu: EmulatorProcess,
) -> None:
    realtime_on_a_fresh_rig(emu, corruption_run)


def corruption_run(rig: SerialRig, emu: EmulatorProcess) -> tuple[list[str], Timing]:
    start(rig)
    emu.command("corrupt 10")
    reads, stale, seqs = 0, 0, set()
    pacer = paced(rig.period_s, 500)
    for k in pacer:
        r = rig.read()
        reads += 1
        seqs.add(r.seq)
        stale += bool(r.status & DeviceStatus.STALE)
        assert math.isfinite(r.hub_angle) and all(math.isfinite(x) for x in r.strains)
        rig.write(0.05 * math.sin(k / 50))
    emu.command("corrupt 0")
    for _ in paced(rig.period_s, 20):  # drain what is in flight
        rig.read()
    corrupted = emu.status()["tx_corrupted"]
    stats = rig.link_stats
    rejected = stats["crc_errors"] + stats["framing_errors"]
    assert corrupted >= 40  # a tenth of ~500 frames
    # Every corrupted frame is rejected and counted (a false sync inside a damaged frame can
    # add one more rejection); its gap in the sequence shows as lost.
    assert corrupted <= rejected <= corrupted + 3
    assert corrupted <= stats["lost"] <= corrupted + 3
    assert rig.state is BackendState.ACTIVE  # reading continued, no exception
    # Timing: a single missing sample is only one period old, never stale by itself (exact in
    # test_serial_lockstep.py); here a stale read needs the machine to delay the next sample.
    failures = []
    if stale:
        failures.append(f"{stale} of {reads} reads stale")
    if len(seqs) < 0.8 * reads:
        failures.append(f"only {len(seqs)} fresh samples in {reads} reads")
    return failures, Timing.measure(pacer, emu, rig)


def test_late_frames_are_counted_and_flagged(emu: EmulatorProcess) -> None:
    realtime_on_a_fresh_rig(emu, latency_run)


def latency_run(rig: SerialRig, emu: EmulatorProcess) -> tuple[list[str], Timing]:
    start(rig, cycles=100)
    healthy = rig.link_stats
    emu.command("latency 0.04")  # 20 periods, twice the 20 ms staleness bound
    stale = 0
    for _ in paced(rig.period_s, 100):
        stale += bool(rig.read().status & DeviceStatus.STALE)
        rig.write(0.0)
    stats = rig.link_stats
    late = stats["late"] - healthy["late"]
    new_samples = stats["samples"] - healthy["samples"]
    assert new_samples >= 50  # frames kept coming, just old
    # Judged per read on the newest sample (a bunch delivered together counts once): with
    # 40 ms of delay nearly every read that got anything got something late.
    assert late >= 30
    assert stats["delay_excess_max_s"] >= 0.035
    # Data 40 ms old is past the bound: not fit to control with (the first 20 ms of reads
    # still ride through on the last timely sample, so about 90 of the 100 reads are flagged).
    assert stale >= 80
    timing = Timing.measure(paced(rig.period_s, 0), emu, rig)
    emu.command("latency 0")
    fresh = 0
    pacer = paced(rig.period_s, 150)
    for _ in pacer:
        fresh += not rig.read().status & DeviceStatus.STALE
        rig.write(0.0)
    assert fresh >= 50  # back to normal once the queue has drained
    assert rig.link_stats["out_of_order"] == 0
    failures = []
    if healthy["late"]:
        failures.append(f"{healthy['late']} late frames on the healthy link")
    if fresh < 125:  # 20 periods to drain the 40 ms queue, then all fresh
        failures.append(f"only {fresh} of 150 reads fresh after the latency went")
    timing.host_late_s = pacer.max_late_s
    return failures, timing


def test_unplug_gives_a_clear_error_and_replug_a_clean_reconfigure(
    serial_rig: SerialRig, emu: EmulatorProcess
) -> None:
    rig = serial_rig
    start(rig)
    emu.command("unplug")
    assert not os.path.exists(emu.port)
    cycles = 0
    # The pty hangs up; a loaded host may first notice the silence: both are DeviceLostError.
    with pytest.raises(DeviceLostError, match="link lost|silent"):
        for _ in paced(rig.period_s, 50):
            cycles += 1
            rig.read()
            rig.write(0.1)
    assert cycles <= 2, (cycles, rig.last_error)  # the first read or write after the pull
    assert rig.state is BackendState.ERROR and "DeviceLostError" in rig.last_error
    with pytest.raises(BackendError, match="could not open port"):
        rig.configure()  # still unplugged: a clear error, still ERROR
    assert rig.state is BackendState.ERROR
    emu.command("replug")
    caps = rig.configure()  # same process, same backend object
    assert caps.name == "serial" and rig.state is BackendState.INACTIVE
    rig.activate()
    seqs = set()
    for _ in paced(rig.period_s, 50):
        seqs.add(rig.read().seq)
        rig.write(0.4)
    assert len(seqs) >= 25  # fresh samples flow again (a loaded host may see a stale one)
    hold(rig, emu, 0.4)


def test_a_stalled_host_trips_the_device_watchdog_after_50_ms(emu: EmulatorProcess) -> None:
    realtime_on_a_fresh_rig(emu, watchdog_run)


def watchdog_run(rig: SerialRig, emu: EmulatorProcess) -> tuple[list[str], Timing]:
    start(rig, torque=0.3)
    hold(rig, emu, 0.3)
    trips_before = emu.status()["watchdog_trips"]
    seen = None
    pacer = paced(rig.period_s, 100)
    for _ in pacer:  # keep reading, stop commanding
        r = rig.read()
        if r.status & DeviceStatus.DEVICE_FAULT:
            seen = r
            break
    assert seen is not None and seen.status & DeviceStatus.WATCHDOG_TRIPPED
    assert not seen.status & DeviceStatus.AMP_ENABLED
    st = emu.status()
    assert st["watchdog_trips"] == trips_before + 1
    assert st["output_torque_nm"] == 0.0 and not st["enabled"]
    # Device time: > 50 ms, and at the first control tick after that (one period later at
    # most), plus however late that tick ran.
    tripped_after = (st["last_output_change_us"] - st["last_command_us"]) * 1e-6
    assert 0.050 < tripped_after <= 0.050 + rig.period_s + st["max_tick_lateness_s"] + SLACK_S
    assert rig.link_stats["device_faults"] >= 1  # the FAULT frame arrived
    rig.deactivate()
    rig.activate()  # re-arms: the latch is cleared by the host
    rig.write(0.2)
    wait_until(lambda: emu.status()["output_torque_nm"] == pytest.approx(0.2), 5.0, "torque")
    return [], Timing.measure(pacer, emu, rig)


def test_an_idle_link_is_kept_drained(serial_rig: SerialRig, emu: EmulatorProcess) -> None:
    rig = serial_rig
    rig.configure()
    time.sleep(0.3)  # nobody reads (INACTIVE, no loop): the idle drain must keep up
    r = rig.read()
    assert not r.status & DeviceStatus.STALE
    stats = rig.link_stats
    assert stats["lost"] == 0 and stats["backlog_flushes"] == 0
    assert emu.status()["tx_dropped"] == 0


def test_a_rate_the_device_refuses_is_a_clear_configure_error(emu: EmulatorProcess) -> None:
    rig = SerialRig(emu.port, rate_hz=300)
    with pytest.raises(BackendError, match=r"refused 300 Hz.*supports"):
        rig.configure()
    rig.close()


def test_a_port_where_nobody_answers_times_out_cleanly() -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        rig = SerialRig(os.ttyname(slave), hello_timeout_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(BackendError, match="no CAPABILITIES"):
            rig.configure()
        assert time.monotonic() - t0 < 1.0
        assert os.read(master, 64).startswith(b"\xa5\x5a\x04\x01")  # HELLOs went out
        rig.close()
    finally:
        os.close(master)
        os.close(slave)
