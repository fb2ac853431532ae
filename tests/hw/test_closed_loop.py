"""A closed loop holding a step through each backend: the lead's ControlLoop with the
strain-feedback controller (kp 3, kv 1.2, g 1), 1.57 rad — at 1 kHz on the sim rig (virtual
time) and at the serial rate through the driver, the pty and the emulated board (real time).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hw_testkit import (
    SERIAL_RATE_HZ,
    EmulatorProcess,
    Timing,
    paced,
    realtime,
    wait_until,
)

from controlcore.analysis import step_metrics
from controlcore.loop import ControlLoop
from controlcore.safety import Mode
from hw.emulator import DeviceEmulator
from hw.serial_rig import SerialRig
from hw.sim import ActuatorOptions, SimRig

STRAIN_FB = {"kp": 3.0, "kv": 1.2, "g": 1.0}
STEP = {"kind": "step", "amplitude": 1.57}


def step_of(loop: ControlLoop):
    rows, _ = loop.ring.read_since(0)
    ix = loop.layout.index
    running = rows[:, ix["mode"]] == int(Mode.RUNNING)
    assert running.any(), "the loop never ran"
    start = int(np.argmax(running))
    seg = rows[start:]
    return step_metrics(
        seg[:, ix["t"]] - seg[0, ix["t"]],
        seg[:, ix["hub_angle"]],
        STEP["amplitude"],
        initial=0.0,
        torque=seg[:, ix["torque"]],
        tip_deflection=seg[:, ix["tip_deflection"]],
    )


@pytest.mark.parametrize(
    ("estimate", "settling_s", "peak_tip_m"),
    [("observer", 1.047, 0.1107), ("filtered", 1.065, 0.1084)],
)
def test_sim_loop_at_1_khz_holds_the_step(
    estimate: str, settling_s: float, peak_tip_m: float
) -> None:
    """Paper Fig. 11 on the 5-mode sim (hub angle from the encoder, estimated tip deflection),
    fed by the delay observer (default) and by the paper's filtered rate. Measured: settling
    1.047 s / 1.065 s, overshoot 0.05 %, peak estimated tip deflection 110.7 / 108.4 mm;
    ±5 % catches a regression."""
    rig = SimRig(clock="virtual", actuator=ActuatorOptions(delay_s=0.0))  # the paper's loop
    loop = ControlLoop(rig, rate_hz=1000.0, virtual_time=True)
    try:
        loop.set_controller("strain_feedback", {**STRAIN_FB, "estimate": estimate})
        loop.set_reference(STEP)
        loop.run(duration_s=2.0)
        loop.run_for(2.2)
        st = loop.status()
        assert st["mode"] == "IDLE" and st["reason"] == "run complete"
        m = step_of(loop)
        assert m.settling_time == pytest.approx(settling_s, rel=0.05)
        assert m.peak_tip_deflection == pytest.approx(peak_tip_m, rel=0.05)
        assert m.overshoot <= 1.0
        assert abs(m.steady_state_error) < 2e-3  # ~one encoder count
    finally:
        loop.shutdown()


def test_serial_path_in_lockstep_holds_the_step_like_the_sim(tmp_path: Path) -> None:
    """The whole serial path (driver, pyserial, pty, emulated board) run by the same
    virtual-time loop as the sim: the board ticks once per COMMAND, so the timing is exact and
    the only differences left are the wire's float32 torques and 16-bit gauge codes."""
    rate = SERIAL_RATE_HZ
    emu = DeviceEmulator(tmp_path / "lockstep-loop", rate_hz=rate, clock="lockstep")
    emu.start()
    rig = SerialRig(emu.port, rate_hz=rate, lockstep=True)
    serial_loop = ControlLoop(rig, rate_hz=rate, virtual_time=True)
    sim_loop = ControlLoop(SimRig(clock="virtual", dt=1.0 / rate), rate_hz=rate, virtual_time=True)
    try:
        assert rig.capabilities.realtime is False and rig.capabilities.extra["lockstep"]
        for loop in (serial_loop, sim_loop):
            loop.set_controller("strain_feedback", STRAIN_FB)
            loop.set_reference(STEP)
            loop.run(duration_s=2.0)
            loop.run_for(2.0 + 1.0 / rate)  # the run ends on this last cycle (t = 2 s)
            assert loop.status()["reason"] == "run complete"
        m_ser, m_sim = step_of(serial_loop), step_of(sim_loop)
        assert m_sim.settling_time <= 1.3  # the reference run itself is sound
        assert m_ser.settling_time <= 1.3 and m_ser.overshoot <= 2.0
        assert abs(m_ser.steady_state_error) < 3.1e-3  # two encoder counts (1.53 mrad each)
        ix = serial_loop.layout.index
        rows_ser = serial_loop.ring.read_since(0)[0]
        rows_sim = sim_loop.ring.read_since(0)[0]
        running = rows_sim[:, ix["mode"]] == int(Mode.RUNNING)
        n = int(running.sum())
        assert n == int((rows_ser[:, ix["mode"]] == int(Mode.RUNNING)).sum()) == 2 * rate
        # Same trajectory to two encoder counts (1.53 mrad each): the wire is transparent. (At
        # 500 Hz both loops chatter at rest, so single counts come and go differently.)
        np.testing.assert_allclose(
            rows_ser[running, ix["hub_angle"]], rows_sim[running, ix["hub_angle"]], atol=3.1e-3
        )
        stats = rig.link_stats
        assert stats["lost"] == stats["crc_errors"] == stats["stale_reads"] == 0, stats
    finally:
        serial_loop.shutdown()
        sim_loop.shutdown()
        emu.stop()


def test_serial_loop_at_1_khz_holds_the_step(emulator: EmulatorProcess) -> None:
    """Real time through pyserial, the pty and the emulated board (same 5-mode plant).

    The board samples on its own clock and applies commands on receipt, so the loop acts on
    samples 0..1 period old (+ pty transit, ~0.2 ms): about 0.7 ms of extra delay at 1 kHz.
    The paper's delay-free loop (preset "paper", the Tustin rate) is unstable from ~0.3 ms
    (controlcore.margins) and limit-cycles at 1 ms; the default strain feedback is fed by the
    delay observer, which tolerates 4.8 ms in total even when the rig reports no delay, so the
    unsynchronised sampling is inside its margin. The lockstep test above shows the path
    itself adds nothing."""
    rate = 1000
    period = 1.0 / rate

    def attempt() -> tuple[list[str], Timing]:
        emulator.command("reset")
        rig = SerialRig(emulator.port, rate_hz=rate)
        loop = ControlLoop(rig, rate_hz=rate)
        try:
            loop.start()
            loop.set_controller("strain_feedback", STRAIN_FB)
            loop.set_reference(STEP)
            loop.run(duration_s=3.0)
            wait_until(lambda: loop.mode is not Mode.RUNNING, 10.0, "the run to end")
            st = loop.status()
            stats = rig.link_stats
            failures = []
            if st["reason"] != "run complete":
                failures.append(f"run ended in {st['mode']}: {st['reason']}")
            else:
                # A host stalled mid-transient holds the last torque: physics then depends on
                # the machine too, so these are judged with the timing.
                m = step_of(loop)
                if m.overshoot > 8.0 or m.settling_time > 2.5:
                    failures.append(f"overshoot {m.overshoot:.1f} %, settling {m.settling_time} s")
                if abs(m.steady_state_error) >= 3e-3:
                    failures.append(f"steady-state error {m.steady_state_error:.4f} rad")
            assert stats["crc_errors"] == stats["framing_errors"] == 0
            timing = Timing.measure(paced(period, 0), emulator, rig)
            tm = st["timing"]
            # A cycle that started on time but was preempted inside is late too.
            timing.host_late_s = max(tm["period_error_max_s"], tm["exec_time_max_s"] - period)
            return failures, timing
        finally:
            loop.shutdown()

    # Six tries, not three: on a 2-vCPU VM about half the 3 s runs at 1 kHz meet the premise
    # (no party more than half a period late); only those are judged, a late one is retried.
    realtime(attempt, period, tries=6)
    assert emulator.status()["output_torque_nm"] == 0.0  # shut down leaves the board safe


@pytest.mark.parametrize("kind", ["sim", "serial"])
def test_a_fault_in_the_loop_leaves_zero_torque_at_the_device(
    kind: str, emulator: EmulatorProcess
) -> None:
    """Supervisor FAULT (hub beyond its limit; on a loaded machine a stale reading may come
    first, which is a FAULT all the same) → the loop deactivates → the device outputs 0."""
    from controlcore.safety import SafetyLimits

    limits = SafetyLimits(hub_angle_limit_rad=0.2)
    if kind == "sim":
        rig = SimRig(clock="virtual")
        loop = ControlLoop(rig, rate_hz=1000.0, virtual_time=True, limits=limits)
    else:
        emulator.command("reset")
        rig = SerialRig(emulator.port, rate_hz=SERIAL_RATE_HZ)
        loop = ControlLoop(rig, rate_hz=SERIAL_RATE_HZ, limits=limits)
    try:
        loop.set_controller("strain_feedback", STRAIN_FB)
        loop.set_reference({"kind": "step", "amplitude": 1.0})
        if kind == "sim":
            loop.run()
            loop.run_for(1.0)
        else:
            loop.start()
            loop.run()
            wait_until(lambda: loop.mode is not Mode.RUNNING, 10.0, "the fault")
        assert loop.mode is Mode.FAULT
        if kind == "sim":
            assert "hub angle" in loop.status()["reason"]
            rig.advance(rig.dt)
            assert rig.applied_torque == 0.0
        else:
            wait_until(
                lambda: (
                    emulator.status()["output_torque_nm"] == 0.0
                    and not emulator.status()["enabled"]
                ),
                2.0,
                "the board to be disabled",
            )
    finally:
        loop.shutdown()
