"""Closed-loop runs through the serial DAQ path ride through late and lost frames (issue 26).

A USB serial link delivers some frames late (bench/RESULTS.md: round trip 0.39 ms p50, 1.2 ms
p99 at 1 kHz, more than one period), so a cycle sometimes finds no new SAMPLE. Such a cycle
is ridden through on the newest reading's own timestamp and counted; only a reading older
than ``SafetyLimits.max_stale_s`` (20 ms, hw/PROTOCOL.md section 7) faults.

- With time made exact (lockstep board, stepped driver clock, the virtual-time loop): a gap of
  15 silent periods mid-step completes the run and is counted exactly; a gap that lasts
  faults on the 21st period without a sample (the first over 20 ms) with zero torque.
- In real time, the README's workflow: ``flexlab emulator --rate 1000`` in its own process,
  a real server (uvicorn, loop process) on ``--backend serial``, homing and a 10 s strain
  feedback step with the shipped limits, ending "run complete".
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from hw_testkit import EmulatorProcess, LossyLockstepRig

from controlcore.loop import ControlLoop
from controlcore.safety import Mode, SafetyLimits
from devkit.live_server import LiveServer, start_server, wait_run_closed
from hw.emulator import DeviceEmulator

RATE_HZ = 1000
DT = 1.0 / RATE_HZ
STRAIN_FB = {"kp": 3.0, "kv": 1.2, "g": 1.0}
STEP = {"kind": "step", "amplitude": 1.0}
BOUND_S = SafetyLimits().max_stale_s  # the shipped bound, 20 ms


class LockstepRun:
    """The virtual-time loop on the real driver, pty and a lockstep board (losses allowed)."""

    def __init__(self, link: Path) -> None:
        self.emu = DeviceEmulator(link, rate_hz=RATE_HZ, clock="lockstep")
        self.emu.start()
        self.rig = LossyLockstepRig(self.emu, rate_hz=RATE_HZ)
        self.loop = ControlLoop(self.rig, rate_hz=RATE_HZ, virtual_time=True)  # shipped limits
        self.loop.set_controller("strain_feedback", STRAIN_FB)
        self.loop.set_reference(STEP)

    def close(self) -> None:
        self.loop.shutdown()
        self.emu.stop()

    def rows(self) -> np.ndarray:
        return self.loop.ring.read_since(0)[0]

    def col(self, name: str) -> np.ndarray:
        return self.rows()[:, self.loop.schema.index[name]]


@pytest.fixture
def lockstep(tmp_path: Path) -> Iterator[LockstepRun]:
    run = LockstepRun(tmp_path / "lockstep-run")
    try:
        yield run
    finally:
        run.close()


def _first_fault(status) -> dict:
    return next(tr for tr in status.transitions if tr["to"] == "FAULT")


def test_a_gap_shorter_than_the_bound_is_ridden_through_and_counted(
    lockstep: LockstepRun, tmp_path: Path
) -> None:
    """15 SAMPLEs muted in the middle of the transient (0.3 s into a 1 rad step): the run ends
    "run complete" and the gap is counted exactly: 15 muted frames = 15 cycles that read the
    old sample (the 15th is 15 ms old) = 15 frames lost by sequence number, none stale."""
    loop, emu = lockstep.loop, lockstep.emu
    loop.run(duration_s=2.0)
    loop.run_for(0.3)
    before = lockstep.rig.link_stats
    emu.set_silent(True)
    loop.run_for(15 * DT)  # 15 commands answered by muted SAMPLEs
    emu.set_silent(False)
    loop.run_for(2.0 - 0.3 - 15 * DT + DT)  # the run ends on the last of these cycles
    st = loop.status()
    assert (st.mode, st.reason) == ("IDLE", "run complete"), st.transitions
    assert st.run["stale_cycles"] == 15
    assert st.run["stale_max_s"] == pytest.approx(15 * DT, abs=1e-12)
    after = lockstep.rig.link_stats
    assert emu.tx_muted == 15
    assert after["lost"] - before["lost"] == 15
    assert after["repeated_reads"] - before["repeated_reads"] == 15
    assert after["stale_reads"] == 0 and after["writes_suppressed"] == 0
    assert after["age_max_s"] == pytest.approx(15 * DT, abs=1e-9)
    assert st.timing["stale_max_s"] >= 15 * DT - 1e-12  # also in the loop's timing
    # Ridden through on the model: against the same run without the gap (same path and board,
    # so any difference is the gap's), the hub angle outside the gap (inside it the reading is
    # frozen by definition) is within 2 encoder counts (measured: 1), the torque commanded
    # blind within 0.05 N·m (measured 0.013: the observer's 3 modes against the board's 5,
    # uncorrected for 15 ms) and after it within 0.1 N·m (measured 0.029). Correcting the
    # observer with the repeated reading instead (what it did before) gave 13 counts and 0.93
    # N·m just after the gap.
    ref = LockstepRun(tmp_path / "lockstep-ref")
    try:
        ref.loop.run(duration_s=2.0)
        ref.loop.run_for(2.0 + DT)
        assert ref.loop.status().reason == "run complete"
        ix = loop.schema.index
        rows, ref_rows = lockstep.rows(), ref.rows()
        n = min(len(rows), len(ref_rows))
        rows, ref_rows = rows[:n], ref_rows[:n]
        running = rows[:, ix["mode"]] == int(Mode.RUNNING)
        assert np.array_equal(running, ref_rows[:, ix["mode"]] == int(Mode.RUNNING))
        assert running.sum() == 2 * RATE_HZ
        # Cycle `last` read the last sample sent; the 15 after it read it again (blind).
        last = int(np.argmax(running)) + int(round(0.3 * RATE_HZ))
        gap = slice(last + 1, last + 16)
        assert np.all(rows[gap, ix["hub_angle"]] == rows[last, ix["hub_angle"]])
        assert rows[last + 16, ix["hub_angle"]] != rows[last, ix["hub_angle"]]  # moving again
        outside = np.ones(n, bool)
        outside[gap] = False
        d_theta = np.abs(rows[:, ix["hub_angle"]] - ref_rows[:, ix["hub_angle"]])[outside]
        assert d_theta.max() <= 2 * 2 * np.pi / 4096 + 1e-12
        d_tau = np.abs(rows[:, ix["torque"]] - ref_rows[:, ix["torque"]])
        assert d_tau[gap].max() < 0.05
        assert d_tau[gap.stop :].max() < 0.1
    finally:
        ref.close()


def test_a_gap_longer_than_the_bound_faults_on_the_first_period_past_it(
    lockstep: LockstepRun,
) -> None:
    """Silence that lasts: the reading taken just before it is ridden through for 20 periods
    (20 ms, not over the bound) and the 21st cycle faults, naming the age and the bound, with
    zero torque in that cycle; the board, still listening, is left at 0 N m and disabled."""
    loop, emu = lockstep.loop, lockstep.emu
    loop.run(duration_s=2.0)
    loop.run_for(0.3)
    t_on = loop.status().t  # the next cycle's loop time: it reads the last sample sent
    emu.set_silent(True)
    loop.run_for(0.030)
    st = loop.status()
    fault = _first_fault(st)
    assert fault["from"] == "RUNNING"
    assert fault["t"] == pytest.approx(t_on + BOUND_S + DT, abs=1e-9)
    assert fault["reason"] == (
        "stale measurement: no fresh reading for 21 ms (bound 20 ms, SafetyLimits.max_stale_s)"
    )
    assert st.run["stale_cycles"] == 21
    t = lockstep.col("t")
    tau = lockstep.col("torque")
    mode = lockstep.col("mode")
    k = int(np.flatnonzero(np.isclose(t, fault["t"], atol=1e-9))[0])
    assert mode[k - 1] == int(Mode.RUNNING) and tau[k - 1] != 0.0
    assert mode[k] == int(Mode.FAULT) and np.all(tau[k:] == 0.0)
    with emu.lock:
        assert emu.core.output_torque_nm == 0.0 and not emu.core.enabled


# --- real time: the README's workflow on a real server ----------------------------------------
@pytest.fixture(scope="module")
def emulator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatorProcess]:
    # The board's thread at SCHED_FIFO, as every hw test runs it (a real board has its own
    # CPU; without the priority a busy VM delays its ticks).
    emu = EmulatorProcess(
        tmp_path_factory.mktemp("emu") / "flexlink-L", rate_hz=RATE_HZ, rt_priority=10
    )
    try:
        yield emu
    finally:
        emu.close()


@pytest.fixture(scope="module")
def serial_server(
    tmp_path_factory: pytest.TempPathFactory, emulator: EmulatorProcess
) -> Iterator[LiveServer]:
    live = start_server(
        tmp_path_factory.mktemp("serial-server"),
        backend="serial",
        backend_options=json.dumps({"port": str(emulator.link)}),
        rate_hz=str(RATE_HZ),
        viser="false",
        lease_ttl_s="600",
    )
    try:
        yield live
    finally:
        assert live.stop() == 0, live.tail()


@pytest.mark.slow
def test_a_10_s_step_at_1_khz_through_the_emulator_runs_complete(
    serial_server: LiveServer, emulator: EmulatorProcess
) -> None:
    """Claim, strain feedback, a 1 rad step for 10 s (homing first, as POST /api/run does by
    default), shipped limits: "run complete", no FAULT. The counters are in the run record and
    in /api/state: every cycle without a fresh sample was ridden through, none came near the
    bound, and the link lost or corrupted nothing (a pty loses no bytes)."""
    with httpx.Client(base_url=serial_server.url, timeout=30.0) as c:
        r = c.post("/api/lease", json={"name": "serial run"})
        assert r.status_code == 200, r.text
        c.headers["Authorization"] = f"Bearer {r.json()['token']}"
        state = c.get("/api/state").json()
        assert state["backend"]["name"] == "serial"
        assert state["backend"]["extra"]["stale_after_s"] == BOUND_S
        assert state["timing"]["rate_hz"] == RATE_HZ
        r = c.put("/api/controller", json={"name": "strain_feedback", "gains": STRAIN_FB})
        assert r.status_code == 200, r.text
        assert c.put("/api/reference", json=STEP).status_code == 200
        before = c.get("/api/state").json()["backend"]["link_stats"]
        r = c.post("/api/run", json={"duration_s": 10.0})
        assert r.status_code == 200, (r.text, serial_server.tail())
        run_id = r.json()["run_id"]
        meta = wait_run_closed(c, run_id, timeout=60.0)
        state = c.get("/api/state").json()
    assert meta["end_reason"] == "run complete", (meta["end_reason"], serial_server.tail())
    assert meta["status"] == "complete" and meta["faults"] == []
    # The run's own counters (/api/state "run", as the loop closed it) and the loop's.
    run = state["run"]
    assert run["end_seq"] is not None and run["duration_s"] == 10.0  # the step run, closed
    assert 0 <= run["stale_max_s"] < BOUND_S  # a FAULT otherwise; here for the message
    # How many cycles find no new sample depends on the phase between the loop's clock and the
    # board's (measured 0.1 to 8 % of a run); each is one of the driver's repeated reads.
    assert 0 <= run["stale_cycles"] < 10.0 * RATE_HZ
    timing = meta["loop_timing"]
    assert timing["stale_cycles"] >= run["stale_cycles"]  # the loop's total includes it
    assert timing["stale_max_s"] < BOUND_S
    # The link, over homing and run: nothing corrupted or lost (a pty loses no bytes), and
    # nothing so stale that a write was zeroed.
    link = state["backend"]["link_stats"]
    for key in ("crc_errors", "framing_errors", "lost", "stale_reads", "writes_suppressed"):
        assert link[key] == before[key], (key, before, link)
    assert link["samples"] - before["samples"] >= 10.0 * RATE_HZ
    assert link["repeated_reads"] - before["repeated_reads"] >= run["stale_cycles"]
