"""The fixed-rate control loop on the simulated rig: virtual time, real time, and a process."""

from __future__ import annotations

import functools
import math
import os
import re
import signal
import threading
import time

import numpy as np
import pytest

from controlcore.backend import BackendState, DeviceLostError
from controlcore.loop import ControlLoop, LoopCommandError
from controlcore.loop_process import LoopProcess
from controlcore.safety import Mode, SafetyLimits
from controlcore.signals import Reading
from controlcore.simrig import SimRig

STRAIN_FB = {"kp": 3.0, "kv": 1.2, "g": 1.0}
# Timing faults off: these tests are about commands and the process boundary, and this shared
# machine (load ~10 on 2 cores) misses real-time deadlines by tens of ms; the stall tests
# below set their own limit.
LENIENT = SafetyLimits(
    max_consecutive_overruns=10**6, max_overruns_per_second=10**6, max_stall_s=math.inf
)


def _virtual_loop(**rig_kw) -> ControlLoop:
    return ControlLoop(SimRig(clock="virtual", **rig_kw), virtual_time=True, ring_seconds=20)


def _handle_members() -> set[str]:
    from controlcore.loop_handle import LoopHandle

    return {n for n in vars(LoopHandle) if not n.startswith("_")}


def _spin_until(predicate, timeout_s: float, what: str):
    """Busy-wait for ``predicate()`` (truthy, returned) within a deadline: these tests time
    the loop's reaction, so they poll without sleeping, but never forever."""
    deadline = time.monotonic() + timeout_s
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout_s} s")
    return value


def _torque_seen(ring, column: int):
    """A predicate: some row read since the last call applied torque (reads the ring on);
    true as the ring's next sequence number then."""
    seq = 0

    def seen() -> int:
        nonlocal seq
        rows, seq = ring.read_since(seq)
        return seq if len(rows) and (rows[:, column] != 0).any() else 0

    return seen


def _columns(loop: ControlLoop, since: int = 0) -> dict[str, np.ndarray]:
    rows, _ = loop.ring.read_since(since)
    return {name: rows[:, k] for k, name in enumerate(loop.schema.names)}


class FaultyRig(SimRig):
    """The real sim rig with a fault injected at a chosen read (not a mock: physics runs)."""

    def __init__(self, *, fault_at: int, kind: str, **kw) -> None:
        super().__init__(clock="virtual", **kw)
        self.fault_at = fault_at
        self.kind = kind
        self.reads = 0
        self.writes: list[float] = []

    def _do_read(self) -> Reading:
        r = super()._do_read()
        self.reads += 1
        if self.reads >= self.fault_at:
            if self.kind == "nan":
                r.strains = r.strains.copy()
                r.strains[1] = math.nan
            elif self.kind == "lost":
                raise DeviceLostError("device unplugged")
            elif self.kind == "frozen":
                r.t = self.fault_at * self.dt  # the same timestamp again and again
        return r

    def _do_write(self, torque_nm: float) -> None:
        super()._do_write(torque_nm)
        self.writes.append(torque_nm)


def test_strain_feedback_holds_a_step_in_virtual_time() -> None:
    loop = _virtual_loop()
    loop.set_controller("strain_feedback", STRAIN_FB)
    loop.set_reference({"kind": "step", "amplitude": 1.57})
    loop.run(duration_s=2.0)
    loop.run_for(2.5)
    c = _columns(loop)
    assert loop.mode is Mode.IDLE and loop.status().reason == "run complete"
    running = c["mode"] == Mode.RUNNING
    assert running.sum() == 2000  # exactly duration × rate cycles
    last = np.nonzero(running)[0][-1]
    assert c["hub_angle"][last] == pytest.approx(1.57, abs=3e-3)
    assert np.abs(c["torque"]).max() <= 5.0
    assert np.all(c["torque"][~running] == 0.0)  # zero torque outside RUNNING


def test_commands_are_validated_and_name_the_field() -> None:
    loop = _virtual_loop()
    with pytest.raises(LoopCommandError) as e:
        loop.set_controller("pid_of_doom", {})
    assert e.value.code == "not_found"
    with pytest.raises(LoopCommandError) as e:
        loop.set_controller("strain_feedback", {"kp": 3, "kv": 1.2, "g": -1.5})
    assert e.value.code == "invalid" and e.value.field == "gains.g"
    with pytest.raises(LoopCommandError) as e:
        loop.set_controller("strain_feedback", {"kp": math.nan})
    assert e.value.code == "invalid" and e.value.field == "gains.kp"
    with pytest.raises(LoopCommandError) as e:
        loop.set_gains({"warp": 9})
    assert e.value.code == "invalid" and "warp" in e.value.field
    with pytest.raises(LoopCommandError) as e:
        loop.run(duration_s=-1)
    assert e.value.field == "duration_s"
    with pytest.raises(LoopCommandError) as e:
        loop.set_reference({"kind": "sine", "amplitude": 0.2, "frequency_hz": 900.0})
    assert e.value.code == "invalid"
    # Nothing above changed the loop.
    assert loop.status().controller["name"] == "joint_pd"


def test_nan_sensor_gives_zero_torque_in_the_same_cycle() -> None:
    rig = FaultyRig(fault_at=300, kind="nan")
    loop = ControlLoop(rig, virtual_time=True)
    loop.set_controller("strain_feedback", STRAIN_FB)
    loop.set_reference({"kind": "step", "amplitude": 1.0})
    loop.run()
    loop.run_for(0.5)
    c = _columns(loop)
    k = 299  # the 300th read is cycle index 299
    assert c["mode"][k - 1] == Mode.RUNNING and c["torque"][k - 1] != 0.0
    assert c["mode"][k] == Mode.FAULT and c["torque"][k] == 0.0
    assert len(rig.writes) == k  # no torque was written in the faulty cycle or after
    assert "unusable measurement" in loop.status().reason


def test_a_vanished_device_faults_and_recovers_after_reset() -> None:
    rig = FaultyRig(fault_at=100, kind="lost")
    loop = ControlLoop(rig, virtual_time=True)
    loop.set_reference({"kind": "step", "amplitude": 0.5})
    loop.run()
    loop.run_for(0.3)  # the loop keeps cycling through the failure
    st = loop.status()
    assert st.mode == "FAULT" and "device unplugged" in st.reason
    assert st.timing["cycles"] == 300
    rig.fault_at = 10**9  # plugged back in
    loop.reset()
    assert loop.mode is Mode.IDLE and rig.state is BackendState.INACTIVE
    loop.run(duration_s=0.1)
    loop.run_for(0.2)
    assert loop.status().reason == "run complete"


def test_frozen_readings_are_stale_and_fault() -> None:
    rig = FaultyRig(fault_at=50, kind="frozen")
    loop = ControlLoop(rig, virtual_time=True)
    loop.run()
    loop.run_for(0.1)
    st = loop.status()
    assert st.mode == "FAULT"
    fault_t = [tr["t"] for tr in st.transitions if tr["to"] == "FAULT"][0]
    # The last fresh reading is cycle 49's; repeats are ridden through until one is older than
    # SafetyLimits.max_stale_s (20 ms): the 21st, at 0.049 + 0.021 s.
    assert fault_t == pytest.approx(0.070, abs=0.5e-3)
    assert st.reason == (
        "stale measurement: no fresh reading for 21 ms (bound 20 ms, SafetyLimits.max_stale_s)"
    )


def test_live_gain_change_and_bumpless_controller_switch() -> None:
    loop = _virtual_loop()
    loop.set_controller("joint_pd", {"kp": 2.0, "kd": 0.8})
    loop.set_reference({"kind": "step", "amplitude": 1.0})
    loop.run()
    loop.run_for(0.4)
    assert loop.set_gains({"kp": 2.5})["gains"]["kp"] == 2.5
    loop.run_for(0.2)
    before = loop.ring.seq
    loop.set_controller("strain_feedback", STRAIN_FB)
    loop.run_for(0.2)
    c = _columns(loop)
    tau = c["torque"]
    jump = abs(tau[before] - tau[before - 1])
    typical = np.abs(np.diff(tau[before - 200 : before])).max()
    # The switch costs no more than the ordinary cycle-to-cycle change (with 20 % margin).
    assert jump <= 1.2 * typical + 1e-6
    assert loop.status().controller["name"] == "strain_feedback"


def test_estop_latches_in_real_time_from_another_thread() -> None:
    loop = ControlLoop(SimRig(clock="realtime"), rate_hz=1000.0, limits=LENIENT)
    loop.start()
    try:
        loop.set_controller("strain_feedback", STRAIN_FB)
        loop.set_reference({"kind": "step", "amplitude": 1.0})
        loop.run()
        _spin_until(_torque_seen(loop.ring, loop.schema.index["torque"]), 10.0, "torque")
        threading.Thread(target=loop.estop).start()
        _spin_until(lambda: loop.mode is Mode.ESTOP, 5.0, "ESTOP")
        mark = loop.ring.seq
        with pytest.raises(LoopCommandError, match="reset first"):
            loop.run()
        # Wait for 50 more cycles, then check that all of them applied zero torque.
        _spin_until(lambda: loop.ring.seq >= mark + 50, 5.0, "50 cycles after the e-stop")
        c = _columns(loop, mark)
        assert np.all(c["torque"] == 0.0) and np.all(c["mode"] == Mode.ESTOP)
        timing = loop.status().timing
        assert timing["cycles"] > 0 and timing["period_error_p99_s"] >= 0.0
    finally:
        loop.shutdown()
    assert loop.backend.state is BackendState.UNCONFIGURED


def test_loop_in_its_own_process_streams_through_shared_memory() -> None:
    factory = functools.partial(SimRig, clock="realtime")
    proc = LoopProcess(factory, rate_hz=1000.0, spin_s=0.0, limits=LENIENT)
    try:
        # A gentle law: this test is about the process boundary, and on a loaded machine a
        # starved real-time sim behaves like a slower sampled loop.
        assert proc.set_controller("joint_pd", {"kp": 1.0, "kd": 0.6})["name"] == "joint_pd"
        proc.set_reference({"kind": "step", "amplitude": 0.5})
        with pytest.raises(LoopCommandError) as e:
            proc.set_controller("nope", {})
        assert e.value.code == "not_found"
        proc.run(duration_s=1.0)
        seq, angles = 0, []
        deadline = time.monotonic() + 30.0  # a 1 s run, on a loaded machine
        while proc.status().mode == "RUNNING" or not angles:
            assert time.monotonic() < deadline, "the 1 s run did not end"
            rows, seq = proc.ring.read_since(seq)
            if rows.size:
                angles.extend(rows[:, proc.schema.index["hub_angle"]].tolist())
        # The beam moved towards 0.5 rad (a loaded machine may starve the real-time sim, so
        # only ask for clear motion), and every cycle's sample arrived: none lost, none doubled.
        assert max(angles) > 0.1
        assert len(angles) == seq
        assert proc.status().reason == "run complete"
        # A crashed loop process reads as FAULT; reset starts a new one.
        proc.kill("test: killed")
        assert proc.status().mode == "FAULT"
        with pytest.raises(LoopCommandError):
            proc.run()
        assert proc.reset()["restarted"] is True
        assert proc.status().mode == "IDLE"
    finally:
        proc.shutdown()


def test_gain_design_happens_before_the_cycle_and_keeps_states() -> None:
    """prepare_gains does the (slow) design outside the loop; commit keeps live states."""
    from controlcore.controllers import make_controller
    from controlcore.model import FlexLinkModel
    from controlcore.signals import Measurement, RefSample

    ctrl = make_controller("lqr", model=FlexLinkModel(n_modes=3), q_integral=5.0)
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    m.hub_angle = 0.48  # inside the integral zone, so the integrator moves
    for _ in range(50):
        ctrl.update(m, RefSample(0.5))
    old_gains = ctrl.gains
    commit = ctrl.prepare_gains(q_theta=20.0)
    assert ctrl.gains is old_gains  # nothing changed before the commit
    for _ in range(5):  # the loop keeps running meanwhile
        ctrl.update(m, RefSample(0.5))
    integral, filter_state, old_K = ctrl._z, ctrl._xy, ctrl._K.copy()
    assert integral != 0.0
    commit()
    assert ctrl.gains.q_theta == 20.0
    assert not np.allclose(ctrl._K, old_K)  # the new design is in
    # The states the cycles above moved (integrator, Kalman state) survived the commit.
    assert ctrl._z == integral and ctrl._xy is filter_state
    with pytest.raises(Exception, match="q_theta"):
        ctrl.prepare_gains(q_theta=-1.0)


def _slow_rig(delay_s: float) -> SimRig:
    """A factory that keeps the loop process's command thread busy (picklable, top level)."""
    import time

    time.sleep(delay_s)  # stands for a slow device open; the test waits on events, not this
    return SimRig(clock="realtime")


def test_estop_does_not_wait_behind_a_slow_command() -> None:
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=LENIENT
    )
    try:
        proc.set_controller("joint_pd", {"kp": 1.0, "kd": 0.6})
        busy = threading.Event()
        done = threading.Event()

        def slow_command() -> None:
            busy.set()
            try:
                proc.replace_backend(functools.partial(_slow_rig, 3.0))
            finally:
                done.set()

        threading.Thread(target=slow_command, daemon=True).start()
        busy.wait(5)
        result = proc.estop()
        assert result == {"mode": "ESTOP"}  # not killed: the loop itself applied it
        assert not done.is_set()  # ...while the slow command was still in progress
        assert proc.alive
        done.wait(30)
        assert proc.status().mode == "ESTOP"
    finally:
        proc.shutdown()


def test_process_status_is_current_after_every_command_and_timing_is_shared() -> None:
    """status() asks the child only when the published status version moved, but a command's
    effect is visible in the very next status(); timing comes from shared memory."""
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=LENIENT
    )
    try:
        for kp in (1.0, 1.5, 2.0, 2.5):
            proc.set_controller("joint_pd", {"kp": kp, "kd": 0.6})
            assert proc.status().controller["gains"]["kp"] == kp
            proc.set_gains({"kp": kp + 0.1})
            assert proc.status().controller["gains"]["kp"] == kp + 0.1
        proc.run()
        assert proc.status().mode == "RUNNING"
        proc.stop()
        st = proc.status()
        assert st.mode == "IDLE" and st.transitions[-1]["to"] == "IDLE"
        # Timing: computed in this process from the child's shared statistics, and current.
        cycles = st.timing["cycles"]
        deadline = time.monotonic() + 10.0
        while proc.status().timing["cycles"] <= cycles + 10:
            assert time.monotonic() < deadline, "the loop's cycle count did not move"
        assert proc.status().timing["exec_time_p99_s"] > 0.0
    finally:
        proc.shutdown()


def test_every_published_row_is_final() -> None:
    """A reader may read up to ring.seq: the newest row already carries its exec_time (the
    old loop patched it in after publishing, so the newest row read 0)."""
    loop = ControlLoop(SimRig(clock="realtime"), rate_hz=1000.0, limits=LENIENT)
    ex = loop.schema.index["exec_time"]
    loop.start()
    try:
        seq, newest = 0, []
        deadline = time.monotonic() + 30.0
        while len(newest) < 200:
            assert time.monotonic() < deadline, f"{len(newest)} reads with rows in 30 s"
            rows, seq = loop.ring.read_since(seq)
            if len(rows):
                assert np.all(rows[:, ex] > 0.0)
                newest.append(rows[-1, ex])
    finally:
        loop.shutdown()
    # Virtual time: t is k·dt (summed per cycle: rounding only) in the schema's "t" column.
    v = _virtual_loop()
    v.run_for(0.05)
    c = _columns(v)
    assert np.allclose(c["t"], np.arange(50) * 1e-3, rtol=0, atol=1e-15)
    assert np.all(c["exec_time"] > 0)


def test_controllers_are_built_with_the_rigs_transport_delay() -> None:
    from controlcore.simrig import ActuatorOptions

    loop = ControlLoop(
        SimRig(clock="virtual", actuator=ActuatorOptions(delay_s=1.5e-3)), virtual_time=True
    )
    assert loop.delay_s == 1.5e-3 and loop.controller.delay_s == 1.5e-3
    loop.set_controller("lqr", {})
    assert loop.controller.delay_s == 1.5e-3
    loop.replace_backend(functools.partial(SimRig, clock="virtual"))  # a rig with no delay
    assert loop.delay_s == 0.0 and loop.controller.delay_s == 0.0
    assert loop.status().controller["name"] == "lqr"


def test_replace_backend_takes_a_factory_and_is_refused_while_running() -> None:
    import dataclasses

    from controlcore.params import FlexLinkParams

    paper = FlexLinkParams.paper()
    stiff = dataclasses.replace(paper, beam_thickness=2 * paper.beam_thickness)
    loop = _virtual_loop()
    built: list[SimRig] = []

    def factory() -> SimRig:
        built.append(SimRig(stiff, clock="virtual"))
        return built[-1]

    loop.replace_backend(factory)
    assert loop.backend is built[0] and loop.model.params == stiff
    loop.run()
    with pytest.raises(LoopCommandError, match="while running") as e:
        loop.replace_backend(factory)
    assert e.value.code == "conflict" and len(built) == 1  # refused before building


class BlockingRig(SimRig):
    """The real-time sim rig whose read blocks once, for ``block_s``, at read ``at``."""

    def __init__(self, *, at: int, block_s: float) -> None:
        super().__init__(clock="realtime")
        self.at, self.block_s = at, block_s
        self.reads = 0
        self.unblocked_at: float | None = None
        self.writes_after_block = 0

    def _do_read(self) -> Reading:
        self.reads += 1
        if self.reads == self.at:
            threading.Event().wait(self.block_s)  # the fault: a read that hangs
            self.unblocked_at = time.monotonic()
        return super()._do_read()

    def _do_write(self, torque_nm: float) -> None:
        if self.unblocked_at is not None:
            self.writes_after_block += 1
        super()._do_write(torque_nm)


def _stalled_ms(reason: str) -> int:
    found = re.match(r"loop stalled (\d+) ms", reason)  # then the likely cause
    assert found, reason
    return int(found.group(1))


def test_a_blocking_read_faults_as_a_stall_before_any_torque() -> None:
    # 0.15 s: far above what this loaded machine's scheduler does to a thread (tens of ms),
    # far below the injected 0.5 s.
    limits = SafetyLimits(
        max_consecutive_overruns=10**6, max_overruns_per_second=10**6, max_stall_s=0.15
    )
    rig = BlockingRig(at=300, block_s=0.5)
    loop = ControlLoop(rig, rate_hz=1000.0, limits=limits)
    loop.start()
    try:
        loop.set_controller("joint_pd", {"kp": 1.0, "kd": 0.6})
        loop.set_reference({"kind": "step", "amplitude": 0.3})
        loop.run()
        deadline = time.monotonic() + 20.0
        while loop.mode is Mode.RUNNING:
            assert time.monotonic() < deadline
        st = loop.status()
        assert st.mode == "FAULT"
        assert 500 <= _stalled_ms(st.reason) < 2000
        assert rig.writes_after_block == 0  # the stalled cycle wrote nothing: zero torque
        assert loop.backend.state is BackendState.INACTIVE  # amplifier disabled
    finally:
        loop.shutdown()


def test_sigstop_of_the_loop_process_faults_naming_the_stall() -> None:
    limits = SafetyLimits(
        max_consecutive_overruns=10**6, max_overruns_per_second=10**6, max_stall_s=0.15
    )
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=limits
    )
    ix = proc.schema.index
    try:
        proc.set_controller("joint_pd", {"kp": 1.0, "kd": 0.6})
        proc.set_reference({"kind": "sine", "amplitude": 0.3, "frequency_hz": 0.5})
        proc.run()
        seq = _spin_until(_torque_seen(proc.ring, ix["torque"]), 10.0, "torque on the rig")
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            threading.Event().wait(1.0)  # the fault: the process stopped for 1 s
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        deadline = time.monotonic() + 20.0
        while proc.status().mode == "RUNNING":
            assert time.monotonic() < deadline
        st = proc.status()
        assert st.mode == "FAULT" and st.alive
        assert 1000 <= _stalled_ms(st.reason) < 5000
        # The reason names the likely cause with the load it measured (realtime.contention_note).
        cause = r": likely CPU contention \(.*load \d+\.\d+, \d+ runnable"
        assert re.search(cause, st.reason), st.reason
        mark = proc.ring.seq
        while proc.ring.seq < mark + 20:  # some cycles after the fault
            assert time.monotonic() < deadline
        rows, _ = proc.ring.read_since(seq)
        late = np.nonzero((rows[:, ix["period_error"]] > 0.9) | (rows[:, ix["exec_time"]] > 0.9))
        k = int(late[0][0])
        # The row of the stalled cycle and every later one: no torque, FAULT. (Had the stop
        # landed between its check and its write, that one row could carry the old torque.)
        after = rows[k + 1 :]
        assert len(after) > 0 and np.all(after[:, ix["torque"]] == 0.0)
        assert np.all(after[:, ix["mode"]] == Mode.FAULT)
    finally:
        proc.shutdown()


def test_a_dead_process_keeps_the_status_shape_and_reset_restores_what_was_live() -> None:
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=LENIENT
    )
    try:
        proc.set_controller("joint_pd", {"kp": 1.3, "kd": 0.5})
        proc.set_reference({"kind": "step", "amplitude": 0.4})
        alive = proc.status()
        assert alive.alive and alive.mode == "IDLE"
        thread = _virtual_loop()
        for name in _handle_members():  # both runners offer the whole LoopHandle
            assert hasattr(proc, name) and hasattr(thread, name), name
        assert list(thread.status().to_dict()) == list(alive.to_dict())
        seq_before = proc.ring.seq
        os.kill(proc.pid, signal.SIGKILL)
        proc._proc.join(5.0)  # reap it: the point is what status says afterwards
        dead = proc.status()
        assert list(dead.to_dict()) == list(alive.to_dict())
        assert not dead.alive and dead.mode == "FAULT" and "SIGKILL" in dead.reason
        assert dead.controller == alive.controller and dead.backend == alive.backend
        last = proc.ring.latest()
        assert proc.ring.seq > seq_before and last[proc.schema.index["mode"]] == Mode.FAULT
        assert last[proc.schema.index["torque"]] == 0.0
        with pytest.raises(LoopCommandError, match="SIGKILL") as e:
            proc.set_gains({"kp": 2.0})
        assert e.value.code == "conflict"
        assert proc.reset()["restarted"] is True
        back = proc.status()
        assert back.alive and back.mode == "IDLE"
        assert back.controller == {"name": "joint_pd", "gains": {"kp": 1.3, "kd": 0.5}}
        assert back.reference["kind"] == "step" and back.reference["amplitude"] == 0.4
    finally:
        proc.shutdown()


class CrashingRig(SimRig):
    """The real-time sim rig whose read raises ``SystemExit`` at read ``at``: an escape no
    cycle catches, so the loop thread ends while its process lives on."""

    def __init__(self, *, at: int) -> None:
        super().__init__(clock="realtime")
        self.at, self.reads = at, 0

    def _do_read(self) -> Reading:
        self.reads += 1
        if self.reads == self.at:
            raise SystemExit("the loop thread's end")
        return super()._do_read()


def test_a_killed_loop_process_is_noticed_through_its_lifeline() -> None:
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=LENIENT
    )
    try:
        if not proc._lifeline.usable:
            pytest.skip("no robust pthread mutexes here: the sentinel is used")
        assert proc.wait_until_ended(0.1) is False  # a live loop
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait_until_ended(10.0) is True
        assert not proc.alive  # counted down from this moment, reaped or not
        st = proc.status()
        assert st.mode == "FAULT" and "SIGKILL" in st.reason, st.reason
        assert "ms after its last cycle" in st.reason
        last = proc.ring.latest()
        assert last[proc.schema.index["mode"]] == Mode.FAULT
        assert last[proc.schema.index["torque"]] == 0.0
        assert proc.reset()["restarted"] is True and proc.status().alive
    finally:
        proc.shutdown()


def test_a_loop_thread_that_ends_in_a_live_process_is_noticed_and_the_process_killed() -> None:
    proc = LoopProcess(functools.partial(CrashingRig, at=500), rate_hz=1000.0, limits=LENIENT)
    try:
        if not proc._lifeline.usable:
            pytest.skip("no robust pthread mutexes here: the sentinel is used")
        child = proc._proc
        assert proc.wait_until_ended(20.0) is True
        st = proc.status()
        assert not st.alive and st.mode == "FAULT"
        assert "thread ended" in st.reason, st.reason
        child.join(10.0)
        assert child.exitcode == -signal.SIGKILL  # made safe: the parent killed it
        assert proc.reset()["restarted"] is True and proc.status().alive
    finally:
        proc.shutdown()


def test_process_validates_and_designs_in_the_parent() -> None:
    """A bad gain is refused without the child (stopped here), a design ships to it, and a
    status of a child that does not answer says so instead of raising."""
    proc = LoopProcess(
        functools.partial(SimRig, clock="realtime"), rate_hz=1000.0, spin_s=0.0, limits=LENIENT
    )
    try:
        os.kill(proc.pid, signal.SIGSTOP)
        try:
            with pytest.raises(LoopCommandError) as e:
                proc.set_controller("lqr", {"q_theta": -1.0})
            assert e.value.field == "gains.q_theta"
            with pytest.raises(LoopCommandError) as e:
                proc.set_gains({"kd": -3.0})
            assert e.value.field == "gains.kd"
            # A valid command needs the child: it times out, and status() still answers.
            with pytest.raises(LoopCommandError, match="did not answer"):
                proc.set_reference({"kind": "step", "amplitude": 0.2})
            # (stalled: no cycle for 0.1 s, so status() does not even ask the child)
            st = proc.status()
            assert st.alive and st.stalled and "stalled" in st.reason
        finally:
            os.kill(proc.pid, signal.SIGCONT)
        assert proc.set_controller("lqr", {"q_theta": 20.0})["gains"]["q_theta"] == 20.0
        assert proc.set_gains({"r": 2.0})["gains"]["r"] == 2.0
        st = proc.status()
        assert st.controller["name"] == "lqr" and st.controller["gains"]["q_theta"] == 20.0
        proc.run(duration_s=0.3)
        _spin_until(lambda: proc.status().mode != "RUNNING", 10.0, "the 0.3 s run's end")
        assert proc.status().reason == "run complete"
    finally:
        proc.shutdown()


def test_a_closed_loop_shaper_is_redesigned_with_the_controller() -> None:
    from controlcore.references import parse_reference_spec

    loop = _virtual_loop()
    shaped = {"kind": "step", "amplitude": 1.0, "shaper": "zv"}
    loop.set_reference(shaped)
    under_pd = loop._reference.shaper
    loop.set_controller("lqr", {})
    under_lqr = loop._reference.shaper
    # The same design, made independently from the spec and the controller now running.
    expected = (
        parse_reference_spec(shaped)
        .build(loop.model, loop_rate_hz=1000.0, controller=loop.controller, delay_s=0.0)
        .shaper
    )
    assert under_lqr.omega == pytest.approx(expected.omega, rel=1e-12)
    assert under_lqr.omega != pytest.approx(under_pd.omega, rel=1e-3)
    # A shaper at a given frequency and damping does not follow the controller.
    loop.set_reference({**shaped, "shaper_frequency_hz": 12.0, "shaper_damping": 0.05})
    fixed = loop._reference.shaper.omega
    loop.set_controller("joint_pd", {})
    assert loop._reference.shaper.omega == fixed == pytest.approx(2 * math.pi * 12.0)


def test_max_stall_setting_overrides_only_the_stall_limit() -> None:
    loop = ControlLoop(SimRig(clock="virtual"), virtual_time=True, max_stall_s=0.25)
    assert loop.limits.max_stall_s == 0.25
    assert loop.limits.torque_limit_nm == loop.backend.capabilities.torque_limit_nm


def test_a_repeated_switch_copies_the_design_and_starts_fresh() -> None:
    from controlcore.loop_commands import ControllerDesigns
    from controlcore.model import FlexLinkModel
    from controlcore.signals import Measurement, RefSample

    model = FlexLinkModel(n_modes=3)
    designs = ControllerDesigns(model, 1e-3, 1e-3)
    a = designs.build("lqr", {"q_theta": 9.0})
    m = Measurement(strains=np.zeros(3), modal=np.zeros(3), modal_rate=np.zeros(3))
    m.hub_angle = 0.3
    first = [a.update(m, RefSample(0.5)) for _ in range(20)]
    b = designs.build("lqr", {"q_theta": 9.0})  # from the cache
    assert b is not a and b.model is model and b.delay_s == 1e-3
    assert np.array_equal(b._K, a._K) and b._K is not a._K
    # Fresh states: the copy answers the same sequence the first instance did from reset.
    assert [b.update(m, RefSample(0.5)) for _ in range(20)] == first
    with pytest.raises(LoopCommandError) as e:
        designs.build("lqr", {"q_theta": -9.0})
    assert e.value.field == "gains.q_theta"


def test_a_live_gain_change_through_the_process_keeps_the_observer_running() -> None:
    """The child adopts the parent's redesign without restarting its estimate: no torque
    bump (a re-primed observer restarts θ̇ at 0: a kv·θ̇ ≈ 1.2 N·m jump on this sine).

    The child's own code path (``_serve``) and the wire format (the model by reference), on a
    virtual-time loop so that the torque is deterministic."""
    from controlcore.loop_process import _dumps, _serve, _Unpickler

    loop = _virtual_loop()
    loop.set_controller("strain_feedback", {})
    loop.set_reference({"kind": "sine", "amplitude": 0.3, "frequency_hz": 0.5})
    loop.run()
    loop.run_for(1.0)  # at 1 s the sine's rate is at its peak, 0.3·π rad/s
    mirror = loop._designs.build("strain_feedback", {})  # the parent's idle copy
    commit = mirror.prepare_gains(observer_torque_noise=0.006)  # a new observer design
    assert "_observer" in commit.updates
    wire = _dumps(
        (1, "commit_gains", ("strain_feedback", mirror.gains.model_dump(), commit), {}), loop.model
    )
    _, method, args, kwargs = _Unpickler(wire, loop.model).load()
    k = loop.ring.seq
    assert _serve(loop, method, args, kwargs)["gains"]["observer_torque_noise"] == 0.006
    loop.run_for(0.2)
    tau = _columns(loop)["torque"]
    typical = np.abs(np.diff(tau[k - 300 : k])).max()
    around = np.abs(np.diff(tau[k - 1 : k + 100])).max()
    assert around <= 2.0 * typical, (around, typical)
