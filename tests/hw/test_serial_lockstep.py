"""The serial driver end to end with time made exact (lockstep emulator, stepped host clock).

Same pty, same pyserial, same driver as on a real link; only the clocks are stepped, so the
period-level claims are checked exactly rather than within a scheduling slack: a silent link
is ridden through until its last sample is older than the 20 ms bound and flagged on the
next read, a lost (corrupted) sample alone never makes a reading stale, and every corrupted
frame is rejected and counted.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from hw_testkit import Lockstep

from controlcore.signals import DeviceStatus
from hw.base import BackendState, DeviceLostError


@pytest.fixture
def ls(tmp_path: Path) -> Iterator[Lockstep]:
    h = Lockstep(tmp_path / "lockstep0")
    h.rig.configure()
    h.rig.activate()
    h.step(0.0)  # drains the sample of the tick that answered ENABLE
    try:
        yield h
    finally:
        h.close()


def test_every_step_reads_the_sample_answering_the_previous_command(ls: Lockstep) -> None:
    seqs = [ls.step(0.1 * (k % 3)).seq for k in range(50)]
    assert seqs == list(range(seqs[0], seqs[0] + 50))
    stats = ls.rig.link_stats
    assert stats["lost"] == stats["crc_errors"] == stats["stale_reads"] == 0
    assert ls.emu.core.output_torque_nm == pytest.approx(0.1 * (49 % 3))


def test_each_corrupted_frame_is_rejected_counted_and_never_makes_a_reading_stale(
    ls: Lockstep,
) -> None:
    for _ in range(10):
        ls.step(0.1)
    ls.emu.set_corrupt_every(5)
    readings = [ls.step(0.1) for _ in range(300)]
    ls.emu.set_corrupt_every(0)
    ls.step(0.1)  # a damaged length byte holds its frame until the next one arrives
    corrupted = ls.emu.tx_corrupted
    stats = ls.rig.link_stats
    assert corrupted == 60  # every 5th of the 300 frames
    assert stats["crc_errors"] + stats["framing_errors"] == corrupted
    assert stats["lost"] == corrupted  # each rejected frame is a gap in the sequence
    fresh = len({r.seq for r in readings})
    assert fresh == 300 - corrupted  # the other readings were all new samples
    assert not any(r.status & DeviceStatus.STALE for r in readings)
    # COMM_ERROR marks the reading that follows a rejection (the supervisor may log it).
    # (Two rejections can land in one drain: one flag for both.)
    flagged = sum(bool(r.status & DeviceStatus.COMM_ERROR) for r in readings)
    assert corrupted - 3 <= flagged <= corrupted
    assert ls.rig.state is BackendState.ACTIVE


def test_silence_is_ridden_through_to_the_bound_then_flagged_and_the_device_gets_zero(
    ls: Lockstep,
) -> None:
    for _ in range(10):
        ls.step(0.5)
    assert ls.emu.core.output_torque_nm == 0.5
    before = ls.rig.link_stats
    ls.emu.set_silent(True)
    bound = round(ls.rig.stale_after_s / ls.period_s)  # 20 ms = 10 periods at 500 Hz
    assert bound == 10
    ridden = [ls.step(0.6) for _ in range(bound)]
    # Up to the bound every read returns the last sample again, unflagged (its age is 1 to
    # 10 periods, not over 20 ms), and the commands go through: a late or lost frame is
    # ridden through, not answered with zero torque.
    assert all(not r.status & DeviceStatus.STALE for r in ridden)
    assert len({r.seq for r in ridden}) == 1
    ls.device_processed_last_command()
    assert ls.emu.core.output_torque_nm == pytest.approx(0.6)
    stats = ls.rig.link_stats
    assert stats["repeated_reads"] - before["repeated_reads"] == bound  # each step reads last
    assert stats["age_max_s"] == pytest.approx(ls.rig.stale_after_s, abs=1e-9)
    assert stats["stale_reads"] == 0
    flagged = ls.step(0.6)  # 11 periods: over the bound, STALE (unusable: the loop faults)
    assert flagged.status & DeviceStatus.STALE and flagged.seq == ridden[0].seq
    # The driver sent 0 N m with that read and sends 0 whatever it is asked from then on;
    # the device (mute, not deaf) applied it before its next tick.
    ls.device_processed_last_command()
    assert ls.emu.core.output_torque_nm == 0.0
    ls.step(0.7)
    ls.device_processed_last_command()
    assert ls.emu.core.output_torque_nm == 0.0
    assert ls.rig.link_stats["writes_suppressed"] >= 1
    # Silent for lost_after_s (0.1 s = 50 periods): the device is lost, ERROR.
    steps = bound + 2
    with pytest.raises(DeviceLostError, match="silent"):
        while steps < 100:
            steps += 1
            ls.step(0.0)
    assert steps in (51, 52)  # 0.1 s after the last frame, give or take float rounding
    assert ls.rig.state is BackendState.ERROR
    ls.emu.set_silent(False)
    ls.rig.configure()
    ls.rig.activate()
    assert not ls.step(0.2).status & DeviceStatus.STALE
