"""The fixed-rate control loop: read → estimate → control → supervise → write → publish.

``ControlLoop`` is the only thing that calls the backend's ``read``/``write`` and the
controller's ``update``. Other threads talk to it through commands (choose a controller, set
gains, set the reference, run, stop, e-stop, reset, replace the rig). Everything a command
computes — validating gains, designing an LQR or a Kalman filter, building a reference — is
done in the caller's thread; the cycle only swaps a reference to the prebuilt object at its
next boundary. Samples go out through the lock-free ``SampleRing``, one final row per cycle
laid out by ``SampleSchema``: a reader may read up to ``ring.seq``.

Two clocks, one cycle function:
- real time (``start()``): a dedicated thread scheduled on absolute deadlines
  t₀ + k·period (no drift). It sleeps until shortly before the deadline and, if asked
  (``spin_s``), spins the last fraction of a millisecond. A cycle that ends past the next
  deadline is an overrun; missed deadlines are skipped, never replayed in a burst. A cycle
  that reaches its torque more than ``SafetyLimits.max_stall_s`` past its deadline (the
  process was stopped, a read blocked) faults before writing.
- virtual time (``virtual_time=True``, ``run_for(seconds)``): the same cycle, as fast as the
  machine allows, advancing the backend's clock one period per cycle. Offline experiments are
  therefore the same code as the live rig.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from . import realtime
from .backend import Backend, BackendState
from .controllers.base import Controller
from .estimation import Estimator
from .homing import ACTIVE, DONE, HomingMove, HomingOptions, describe, wait_for_end
from .loop_commands import (
    ControllerDesigns,
    LoopCommandError,
    build_reference,
    command_error,
    design_model,
    design_params,
    follows_the_controller,
)
from .loop_handle import LoopStatus
from .loop_stats import LoopStats
from .model import FlexLinkModel
from .references import Reference
from .ring import SampleRing
from .safety import Mode, SafetyLimits, Supervisor
from .signals import DeviceStatus, Measurement, Reading, RefSample, SampleSchema

# The command builders live in loop_commands; LoopCommandError and design_model are
# re-exported from here (their users import them from controlcore.loop).
__all__ = ["ControlLoop", "LoopCommandError", "design_model"]

log = logging.getLogger("flexlab.loop")

_DEFAULT_CONTROLLER: dict[str, Any] = {"name": "joint_pd", "gains": {}}
# The paper's headline move (its Fig. 9): a fresh console's first Run does what the tour says.
_DEFAULT_REFERENCE: dict[str, Any] = {"kind": "step", "amplitude": 1.57}


class ControlLoop:
    """Runs one backend with one controller at a fixed rate.

    Parameters
    ----------
    backend:
        A ``Backend`` (configured here if it is not yet).
    model:
        The design model the estimator and controllers use (what the rig is believed to be).
        Default: ``design_model(backend)``.
    rate_hz:
        Loop rate [Hz].
    virtual_time:
        Run cycles only through ``run_for`` as fast as possible, advancing the backend's clock.
    ring_seconds:
        Seconds of samples the ring buffer keeps.
    spin_s:
        Real-time mode: spin (instead of sleeping) for the last ``spin_s`` seconds before each
        deadline. 0 in a process shared with other Python threads; ~3e-4 in a loop process.
    estop_flag:
        Optional ``controlcore.estop_latch.EstopLatch`` checked at the top of every cycle: a
        press e-stops in that cycle without going through the command queue, and the cycle
        acknowledges it once its row (torque 0) is published.
    max_stall_s:
        Overrides ``limits.max_stall_s`` [s] (keeping the other limits), e.g. from a setting.
    """

    def __init__(
        self,
        backend: Backend,
        model: FlexLinkModel | None = None,
        *,
        rate_hz: float = 1000.0,
        virtual_time: bool = False,
        ring_seconds: float = 120.0,
        limits: SafetyLimits | None = None,
        spin_s: float = 0.0,
        shared_ring: bool = False,
        controller: dict[str, Any] | None = None,
        reference: dict[str, Any] | None = None,
        estop_flag: Any = None,
        max_stall_s: float | None = None,
        lifeline: Any = None,
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 20_000.0):
            raise ValueError(f"rate_hz must be in [1, 20000], got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.virtual_time = virtual_time
        self.spin_s = float(spin_s)
        self._estop_flag = estop_flag
        self._estop_press = 0  # a latch press applied in this cycle, acknowledged after publish
        self._cycle_started = 0.0  # [s, monotonic] this cycle's start, stamped into the latch
        # Held by the real-time thread for its whole life (controlcore.lifeline): a waiter in
        # another process learns of the thread's death within microseconds.
        self._lifeline = lifeline
        self._held = threading.Event()
        self.backend = backend
        if backend.state is BackendState.UNCONFIGURED:
            backend.configure()
        caps = backend.capabilities
        self.model = model or design_model(backend)
        self._designs = ControllerDesigns(self.model, self.dt, self.delay_s)
        self.estimator = Estimator(self.model, self.dt)
        self.schema = SampleSchema(caps.n_gauges, self.estimator.n_modal)
        self.ring = SampleRing(
            max(16, int(ring_seconds * self.rate_hz)), self.schema.width, shared=shared_ring
        )
        self.limits = limits or SafetyLimits(torque_limit_nm=caps.torque_limit_nm)
        if max_stall_s is not None:
            self.limits = dataclasses.replace(self.limits, max_stall_s=max_stall_s)
        self.supervisor = Supervisor(self.limits, dt=self.dt)
        # A stall or overrun FAULT names the likely cause: the load and steal it measured.
        self.supervisor.explain_lateness = realtime.contention_note
        self._stats = LoopStats(shared=shared_ring)
        self._row = np.zeros(self.schema.width)
        self._col = _Columns(self.schema)
        # Command queue: closures applied at the next cycle boundary in the loop thread.
        self._commands: collections.deque[tuple[Callable[[], Any], dict]] = collections.deque()
        self._commands_applied = 0
        self._thread: threading.Thread | None = None
        self._stop_flag = threading.Event()
        self._closed = False
        self._t = 0.0  # loop time [s]
        self._deadline: float | None = None  # this cycle's deadline [s, monotonic]; real time
        self._last_torque = 0.0
        self._last_ref = RefSample()
        self._last_reading_t: float | None = None
        self._same_reading = 0  # cycles in a row without a fresh reading
        # ... and in the current run: the run's id, its count, its longest spell [s]
        self._run_stale: dict[str, Any] = {"run_id": 0, "stale_cycles": 0, "stale_max_s": 0.0}
        self._run: dict[str, Any] = {
            "id": 0,
            "start_seq": 0,
            "end_seq": None,
            "duration_s": None,
            "t0": 0.0,
        }
        self._backend_error = ""
        self._homing: HomingMove | None = None  # set while a homing move runs
        ctrl_spec = controller or _DEFAULT_CONTROLLER
        self._controller = self._build_controller(
            ctrl_spec["name"], ctrl_spec.get("gains", {}), ctrl_spec.get("design_delay_s")
        )
        self._controller_spec = self._spec_of(self._controller)
        self._reference, self._reference_spec = self._build_reference(
            reference or _DEFAULT_REFERENCE
        )

    @property
    def layout(self) -> SampleSchema:
        """Old name of ``schema`` (kept until server/ and tests moved)."""
        return self.schema

    # --- building blocks (caller's thread) -----------------------------------------------
    @property
    def delay_s(self) -> float:
        """The backend's known command-to-torque delay [s], handed to every controller."""
        return self.backend.capabilities.transport_delay_s

    def _build_controller(
        self, name: str, gains: dict[str, Any], design_delay_s: float | None = None
    ) -> Controller:
        return self._designs.build(name, gains, design_delay_s)

    @staticmethod
    def _spec_of(ctrl: Controller) -> dict[str, Any]:
        return {"name": ctrl.name, "gains": ctrl.gains.model_dump()}

    def _build_reference(
        self, spec: dict[str, Any], controller: Controller | None = None
    ) -> tuple[Reference, dict[str, Any]]:
        ctrl = controller or self._controller
        return build_reference(self.model, self.rate_hz, spec, ctrl, self.delay_s)

    # --- commands (any thread) -----------------------------------------------------------
    def _submit(self, apply: Callable[[], Any], timeout_s: float = 2.0) -> Any:
        """Apply a closure at the next cycle boundary (or now, when no thread runs cycles)."""
        if self._closed:
            raise LoopCommandError("conflict", "the control loop is shut down")
        thread = self._thread
        if thread is None or not thread.is_alive():
            return apply()
        box: dict[str, Any] = {"done": threading.Event()}
        self._commands.append((apply, box))
        if not box["done"].wait(timeout_s):
            raise LoopCommandError("conflict", "the control loop did not answer in time")
        if "error" in box:
            raise box["error"]
        return box.get("result")

    def set_controller(self, name: str, gains: dict[str, Any] | None = None) -> dict[str, Any]:
        """Choose a controller; while running the switch is bumpless. A reference shaped on
        the closed loop is redesigned for the new controller and swapped with it."""
        new = self._build_controller(name, gains or {})
        spec = self._reference_spec
        reference = self._build_reference(spec, new) if follows_the_controller(spec) else None
        return self.install_controller(new, reference)

    def install_controller(
        self, new: Controller, reference: tuple[Reference, dict[str, Any]] | None = None
    ) -> dict[str, Any]:
        """Switch to a prebuilt controller (designed on this loop's model, rate and delay),
        and to a prebuilt reference with it when one is given."""

        def apply() -> dict[str, Any]:
            if self.supervisor.mode is Mode.RUNNING:
                new.bumpless_from(self.estimator.measurement, self._last_ref, self._last_torque)
            self._controller = new
            self._controller_spec = self._spec_of(new)
            if reference is not None:
                self._reference, self._reference_spec = reference
            return dict(self._controller_spec)

        return self._submit(apply)

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]:
        """Change some gains of the current controller, live (states are kept)."""
        if not isinstance(gains, dict):
            raise LoopCommandError("invalid", "gains must be an object", "gains")
        ctrl = self._controller
        try:
            commit = ctrl.prepare_gains(**gains)  # validation and design, in this thread
        except Exception as exc:
            raise command_error(exc, "gains") from exc
        return self.commit_gains(ctrl, commit)

    def commit_gains(self, ctrl: Controller, commit: Callable[[], None]) -> dict[str, Any]:
        """Apply a prepared gain change of ``ctrl`` at the next boundary (if it is still live)."""

        def apply() -> dict[str, Any]:
            if self._controller is not ctrl:
                raise LoopCommandError("conflict", "the controller changed meanwhile")
            commit()
            self._controller_spec = self._spec_of(ctrl)
            return dict(self._controller_spec)

        return self._submit(apply)

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        return self.install_reference(*self._build_reference(spec))

    def install_reference(self, ref: Reference, clean: dict[str, Any]) -> dict[str, Any]:
        """Switch to a prebuilt reference (``clean``: its spec as the status shows it)."""

        def apply() -> dict[str, Any]:
            self._reference, self._reference_spec = ref, clean
            return dict(clean)

        return self._submit(apply)

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        """IDLE → RUNNING; the reference's time restarts at 0."""
        if duration_s is not None and not (
            isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0
        ):
            raise LoopCommandError(
                "invalid", "duration_s must be a finite number > 0", "duration_s"
            )

        def apply() -> dict[str, Any]:
            sup = self._activate_from_idle()
            self._controller.reset()
            sup.start(self._t)
            self._run = {
                "id": self._run["id"] + 1,
                "start_seq": self.ring.seq,
                "end_seq": None,
                "duration_s": duration_s,
                "t0": self._t,
            }
            return self.run_info()

        return self._submit(apply)

    def _activate_from_idle(self) -> Supervisor:
        """Loop thread, before IDLE → RUNNING: refuse other modes, activate the backend."""
        sup = self.supervisor
        if sup.mode is Mode.RUNNING:
            raise LoopCommandError("conflict", "already running")
        if sup.mode in (Mode.FAULT, Mode.ESTOP):
            raise LoopCommandError("conflict", f"in {sup.mode.name} ({sup.reason}); reset first")
        began = time.monotonic()
        try:
            self.backend.activate()
        except Exception as exc:
            sup.fault(self._t, f"backend: {exc}")
            raise LoopCommandError("conflict", f"backend cannot activate: {exc}") from exc
        if self._deadline is not None:
            # Activating is no stall: the amplifier comes up at 0 N·m and nothing was held.
            # (A serial board's ENABLE round trip alone took over 5 ms on a loaded machine.)
            self._deadline += time.monotonic() - began
        return sup

    def stop(self) -> dict[str, Any]:
        def apply() -> dict[str, Any]:
            self.supervisor.stop(self._t, "stop")
            self._leave_running()
            return self.run_info()

        return self._submit(apply)

    def estop(self) -> dict[str, Any]:
        """Emergency stop: zero torque now, latched until reset(). Always accepted."""

        def apply() -> dict[str, Any]:
            self.supervisor.estop(self._t)
            self._leave_running()
            return {"mode": self.supervisor.mode.name}

        if self._closed:
            return {"mode": "ESTOP"}
        try:
            return self._submit(apply, timeout_s=0.5)
        except LoopCommandError:
            # The loop is wedged: make the hardware safe from this thread.
            self.supervisor.estop(self._t, "emergency stop (loop unresponsive)")
            try:
                self.backend.deactivate()
            except Exception as exc:  # noqa: BLE001 - the device watchdog covers a dead link
                self._backend_error = f"deactivate after e-stop: {type(exc).__name__}: {exc}"
                log.error(
                    "emergency stop: the loop did not answer and the backend could not be "
                    "deactivated (%s); the device's watchdog must zero the output",
                    self._backend_error,
                )
            return {"mode": "ESTOP"}

    def fault(self, reason: str) -> dict[str, Any]:
        """FAULT now with ``reason`` (torque 0 from the next cycle on), from any thread."""

        def apply() -> dict[str, Any]:
            self.supervisor.fault(self._t, reason)
            self._leave_running()
            return {"mode": self.supervisor.mode.name}

        return self._submit(apply, timeout_s=0.5)

    def reset(self, rig: bool = False) -> dict[str, Any]:
        """FAULT/ESTOP → IDLE; reconfigures a backend that is in ERROR.

        ``rig=True`` (a simulated rig only) also rebuilds the rig from its configuration, at
        rest at θ = 0; on hardware it is refused (LoopCommandError "conflict", field "rig").
        """
        if rig:
            factory = self.rig_factory()
            if factory is None:
                raise LoopCommandError(
                    "conflict", "only a simulated rig can be reset to rest", "rig"
                )
            if self.supervisor.mode is Mode.RUNNING:
                raise LoopCommandError("conflict", "stop the run before resetting the rig")
            self.replace_backend(factory)

        def apply() -> dict[str, Any]:
            if self.backend.state is BackendState.ERROR:
                try:
                    self.backend.configure()
                except Exception as exc:
                    raise LoopCommandError("conflict", f"backend still failing: {exc}") from exc
                self._backend_error = ""
            self.supervisor.reset(self._t)
            self.estimator.reset()
            self._same_reading = 0
            return {"mode": self.supervisor.mode.name, "rig_reset": rig}

        return self._submit(apply)

    def rig_factory(self) -> Callable[[], Backend] | None:
        """A factory of the same simulated rig at rest at θ = 0, or None (not a sim rig)."""
        config = getattr(self.backend, "config", None)
        build = getattr(config, "build", None)
        if build is None:
            return None
        rate, clock = self.rate_hz, getattr(self.backend, "clock", "realtime")
        return lambda: build(rate, clock=clock)

    def home(
        self,
        *,
        torque_limit_nm: float = 1.0,
        timeout_s: float | None = None,
        wait: bool | None = None,
    ) -> dict[str, Any]:
        """IDLE → RUNNING (reason "homing") → IDLE "homed": a slow joint move to θ = 0.

        The torque is capped at ``torque_limit_nm`` [N m] and the hub-angle limit relaxed to
        the start angle + 0.5 rad for this move only (tip deflection, stall, oscillation and
        e-stop stay on); FAULT "homing timed out" after ``timeout_s`` [s] (default: the
        reference's duration + 10 s). The user's controller and reference are untouched.
        From FAULT/ESTOP: reset() first. ``wait`` (default: in real time) blocks until the
        move ends; in virtual time the move runs in run_for().
        """
        try:
            options = HomingOptions(torque_limit_nm=torque_limit_nm, timeout_s=timeout_s)
        except ValueError as exc:
            field = "timeout_s" if "timeout" in str(exc) else "torque_limit_nm"
            raise LoopCommandError("invalid", str(exc), field) from exc
        move = HomingMove(self.model, self.dt, options)  # built here, not in the cycle

        def apply() -> dict[str, Any]:
            sup = self._activate_from_idle()
            m = self.estimator.measurement
            theta0 = m.hub_angle if math.isfinite(m.hub_angle) else 0.0
            move.begin(m.t, theta0)
            self._homing = move
            sup.start(
                self._t,
                "homing",
                hub_angle_limit_rad=max(self.limits.hub_angle_limit_rad, move.angle_limit),
                torque_limit_nm=options.torque_limit_nm,
            )
            return {
                "from_rad": theta0,
                "duration_s": move.duration,
                "timeout_s": move.timeout,
                "torque_limit_nm": options.torque_limit_nm,
                "seq": self.ring.seq,
            }

        info = self._submit(apply)
        if wait is None:
            wait = not self.virtual_time
        if not wait:
            return {"mode": "RUNNING", "reason": "homing", "homing": info}
        return self.wait_homed(info)

    def wait_homed(self, info: dict[str, Any]) -> dict[str, Any]:
        """Block until the homing move ``info`` (from home()) ended; the end state."""
        row = wait_for_end(
            self.ring, self.schema, info["seq"], info["timeout_s"], int(Mode.RUNNING)
        )
        if row is None:  # the plant's clock fell far behind the wall clock
            self.stop()
        sup = self.supervisor
        return {
            "mode": sup.mode.name,
            "reason": sup.reason,
            "homing": info,
            **describe(row, self.schema),
        }

    def replace_backend(self, factory: Callable[[], Backend]) -> dict[str, Any]:
        """Swap the backend for ``factory()`` (e.g. a sim rig with new parameters); only while
        not RUNNING. The new backend, model, estimator and controller are built here."""
        if self.supervisor.mode is Mode.RUNNING:
            raise LoopCommandError("conflict", "cannot change the rig while running")
        # A backend object (not callable) is still accepted until server/ passes factories.
        backend = factory() if callable(factory) else factory
        try:
            if backend.state is BackendState.UNCONFIGURED:
                backend.configure()
            if backend.capabilities.n_gauges != self.schema.n_gauges:
                raise LoopCommandError("invalid", "the new backend has another number of gauges")
            model = FlexLinkModel(design_params(backend) or self.model.params, self.model.n_modes)
            estimator = Estimator(model, self.dt)
            designs = ControllerDesigns(model, self.dt, backend.capabilities.transport_delay_s)
            controller = designs.build(
                self._controller_spec["name"], self._controller_spec["gains"]
            )
        except BaseException:
            backend.close()
            raise

        def apply() -> Backend:
            if self.supervisor.mode is Mode.RUNNING:
                raise LoopCommandError("conflict", "cannot change the rig while running")
            old = self.backend
            self.backend, self.model, self.estimator = backend, model, estimator
            self._designs, self._controller = designs, controller
            self._last_reading_t = None
            return old

        try:
            old = self._submit(apply)
        except BaseException:
            backend.close()
            raise
        old.close()  # outside the cycle: closing a port may take a while
        return {"backend": backend.capabilities.to_dict()}

    # --- status (any thread) -------------------------------------------------------------
    def run_info(self) -> dict[str, Any]:
        """The run's ids and bounds, and its cycles without a fresh reading (ridden through)."""
        info = {k: v for k, v in self._run.items() if k != "t0"}
        stale = self._run_stale
        same = stale["run_id"] == info["id"]
        info["stale_cycles"] = stale["stale_cycles"] if same else 0
        info["stale_max_s"] = stale["stale_max_s"] if same else 0.0
        return info

    @property
    def stats_shm_name(self) -> str | None:
        """Shared-memory name of the timing statistics (``shared_ring=True``), else None."""
        return self._stats.ring.shm_name

    def wait_until_ended(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s``; True once the real-time thread has ended (a crash, or
        shutdown). A virtual-time loop has no thread: this just waits."""
        thread = self._thread
        if thread is None:
            self._stop_flag.wait(timeout_s)
            return False
        thread.join(timeout_s)
        return not thread.is_alive()

    @property
    def alive(self) -> bool:
        """Cycles are being run: the real-time thread lives, or virtual time (run_for)."""
        if self._closed:
            return False
        return self.virtual_time or (self._thread is not None and self._thread.is_alive())

    def status(self, timing: bool = True) -> LoopStatus:
        """Mode, controller, reference, run, backend, limits and (``timing``) loop timing."""
        sup = self.supervisor
        return LoopStatus(
            alive=self.alive,
            mode=sup.mode.name,
            reason=sup.reason,
            controller=dict(self._controller_spec),
            reference=dict(self._reference_spec),
            timing=self._stats.summary(self.rate_hz) if timing else {},
            transitions=[tr.to_dict() for tr in list(sup.transitions)],
            run=self.run_info(),
            backend=self._backend_view(),
            backend_error=self._backend_error,
            limits=self.limits.to_dict(),
            t=self._t,
            virtual_time=self.virtual_time,
            realtime_factor=self._stats.realtime_factor(self.dt) if timing else 0.0,
            thermal_load=sup.thermal.load,
        )

    def status_version(self) -> tuple[bool, int]:
        """Changes whenever the status can have (a command applied, a transition, a death)."""
        return self.alive, self._commands_applied + self.supervisor.transition_count

    def quick_status(self) -> LoopStatus:
        """The status without timing (this loop's status never waits)."""
        return self.status(timing=False)

    def _backend_view(self) -> dict[str, Any]:
        """Capabilities and state, and a serial link's counters (lost, late, stale reads...)."""
        view = {**self.backend.capabilities.to_dict(), "state": self.backend.state.value}
        link = getattr(self.backend, "link_stats", None)
        if isinstance(link, dict):
            view["link_stats"] = link
        return view

    @property
    def mode(self) -> Mode:
        return self.supervisor.mode

    @property
    def controller(self) -> Controller:
        return self._controller

    # --- the cycle (loop thread) ---------------------------------------------------------
    def _cycle(self, period_error: float) -> None:
        """One cycle at loop time self._t. Real-time path."""
        started = time.perf_counter()
        self._cycle_started = time.monotonic() if self._estop_flag is not None else 0.0
        self._take_commands()
        reading = self._read()
        m = self._estimate(reading)
        ref, wanted = self._control(m)
        torque = self._supervise(m, ref, wanted)
        torque = self._write(torque)
        self._publish(m, ref, wanted, torque, period_error, time.perf_counter() - started)

    def _take_commands(self) -> None:
        """The out-of-band e-stop flag, then queued commands (each only swaps references)."""
        flag = self._estop_flag
        if flag is not None:
            press = flag.pending()  # pressed by another process, without a command slot
            if press:
                self.supervisor.estop(self._t, "emergency stop")
                self._estop_press = press
        while self._commands:
            apply, box = self._commands.popleft()
            try:
                box["result"] = apply()
            except Exception as exc:  # noqa: BLE001 - handed back to the caller
                box["error"] = exc
            self._commands_applied += 1
            box["done"].set()

    def _read(self) -> Reading | None:
        try:
            return self.backend.read()
        except Exception as exc:  # noqa: BLE001 - any backend failure → FAULT, safe state
            self._backend_failed(exc)
            return None

    def _backend_failed(self, exc: Exception) -> None:
        if not self._backend_error:
            self._backend_error = f"{type(exc).__name__}: {exc}"
        self.supervisor.fault(self._t, f"backend: {self._backend_error}")

    def _estimate(self, reading: Reading | None) -> Measurement:
        """Update the estimates; a missing or repeated (stale) reading marks them invalid."""
        if reading is None:
            m = self.estimator.measurement
            m.valid = False
            return m
        m = self.estimator.update(reading)
        if reading.t == self._last_reading_t:
            # No fresh sample this cycle (a late or lost frame): ridden through, since the
            # estimator and the observer work on each reading's own timestamp; counted.
            self._same_reading += 1
            self._count_stale()
        else:
            self._same_reading = 0
        self._last_reading_t = reading.t
        age_s = self._same_reading * self.dt
        too_old = age_s > self.limits.max_stale_s + 1e-12
        if too_old or reading.status & DeviceStatus.STALE:
            m.valid = False
            m.status |= DeviceStatus.STALE
            if self.supervisor.mode is Mode.RUNNING:
                self.supervisor.fault(self._t, self._stale_reason(age_s, too_old, reading))
        return m

    def _stale_reason(self, age_s: float, too_old: bool, reading: Reading) -> str:
        if too_old:
            return (
                f"stale measurement: no fresh reading for {age_s * 1e3:.0f} ms "
                f"(bound {self.limits.max_stale_s * 1e3:g} ms, SafetyLimits.max_stale_s)"
            )
        bound = self.backend.capabilities.extra.get("stale_after_s")
        within = f" within {bound * 1e3:g} ms" if isinstance(bound, int | float) else ""
        status = int(reading.status)
        return f"stale measurement: the rig had no fresh sample{within} (status {status})"

    def _count_stale(self) -> None:
        """Count a cycle of the run without a fresh reading (LoopStats counts them all)."""
        if self.supervisor.mode is not Mode.RUNNING or self._homing is not None:
            return
        run = self._run_stale
        if run["run_id"] != self._run["id"]:
            run.update(run_id=self._run["id"], stale_cycles=0, stale_max_s=0.0)
        run["stale_cycles"] += 1
        age_s = self._same_reading * self.dt
        if age_s > run["stale_max_s"]:
            run["stale_max_s"] = age_s

    def _control(self, m: Measurement) -> tuple[RefSample, float]:
        """The reference at run time and the controller's torque (0 unless RUNNING)."""
        sup = self.supervisor
        running = sup.mode is Mode.RUNNING
        if running and self._homing is not None:
            return self._home_step(m)
        t_run = self._t - self._run["t0"]
        ref = self._reference.evaluate(t_run if running else 0.0)
        if not running:
            return ref, 0.0
        duration = self._run["duration_s"]
        if duration is not None and t_run >= duration - 1e-9:
            sup.stop(self._t, "run complete")
            return ref, 0.0
        try:
            return ref, float(self._controller.update(m, ref))
        except Exception as exc:  # noqa: BLE001
            sup.fault(self._t, f"controller error: {type(exc).__name__}: {exc}")
            return ref, 0.0

    def _home_step(self, m: Measurement) -> tuple[RefSample, float]:
        """A homing cycle: the homing law's torque, or its end (IDLE "homed" / FAULT)."""
        move, sup = self._homing, self.supervisor
        torque = move.update(m)
        if move.state != ACTIVE:
            if move.state == DONE:
                sup.stop(self._t, DONE)
            else:
                sup.fault(self._t, move.state)
        return move.ref, torque

    def _supervise(self, m: Measurement, ref: RefSample, wanted: float) -> float:
        """The torque allowed this cycle: limits, stall, oscillation and I²t checks."""
        sup, t = self.supervisor, self._t
        if self._deadline is not None:
            sup.check_stall(t, time.monotonic() - self._deadline)
        torque = sup.check(t, m, wanted)
        # The slow-divergence check needs a law that tracks the reference. Not homing: it may
        # start on an arm still coasting after a fault or an e-stop, whose error from the
        # homing path then grows for a while by design; the move is torque-limited and has
        # its own timeout. Not an open-loop law either: it ignores the reference.
        tracking = self._homing is None and self._controller.follows_reference
        sup.observe(t, wanted, torque, ref, tracking=tracking)
        return torque if sup.mode is Mode.RUNNING else 0.0

    def _write(self, torque: float) -> float:
        """Command the torque while RUNNING; otherwise leave the backend's active state."""
        if self.supervisor.mode is Mode.RUNNING:
            try:
                self.backend.write(torque)
            except Exception as exc:  # noqa: BLE001
                self._backend_error = f"{type(exc).__name__}: {exc}"
                self.supervisor.fault(self._t, f"backend: {self._backend_error}")
        if self.supervisor.mode is not Mode.RUNNING:
            torque = 0.0
            self._leave_running()
        self._last_torque = torque
        return torque

    def _leave_running(self) -> None:
        """Close the run and deactivate (safe command) once the supervisor left RUNNING."""
        if self.supervisor.mode is Mode.RUNNING:
            return
        self._homing = None
        if self._run["end_seq"] is None and self._run["id"] > 0:
            self._run["end_seq"] = self.ring.seq
        if self.backend.state is BackendState.ACTIVE:
            try:
                self.backend.deactivate()
            except Exception as exc:  # noqa: BLE001
                self._backend_error = str(exc)

    def _publish(
        self,
        m: Measurement,
        ref: RefSample,
        wanted: float,
        torque: float,
        period_error: float,
        exec_time: float,
    ) -> None:
        """Write the cycle's final row (through the schema's indices) and publish it."""
        row, c = self._row, self._col
        row[c.t] = self._t
        row[c.hub_angle] = m.hub_angle
        row[c.hub_rate] = m.hub_rate
        row[c.tip_deflection] = m.tip_deflection
        row[c.tip_angle] = m.tip_angle
        row[c.root_moment] = m.root_moment
        row[c.strains] = m.strains
        row[c.modal] = m.modal
        row[c.torque] = torque
        row[c.torque_requested] = wanted
        row[c.reference] = ref.value
        row[c.reference_rate] = ref.rate
        row[c.mode] = int(self.supervisor.mode)
        row[c.exec_time] = exec_time
        row[c.period_error] = period_error
        self._last_ref = ref
        self.ring.append(row)

    def _account(self, exec_time: float, period_error: float, overran: bool, start: float) -> None:
        """After publishing: timing statistics and the overrun rules."""
        version = self._commands_applied + self.supervisor.transition_count
        self._stats.record(period_error, exec_time, overran, version, start, self._same_reading)
        self.supervisor.record_cycle(self._t, overran)
        flag = self._estop_flag
        if flag is not None:
            # After the row (ESTOP, torque 0) and the status version are out: a presser that
            # sees the acknowledgement and asks for the status finds the ESTOP in it.
            if self._estop_press:
                flag.acknowledge(self._estop_press, self.ring.seq - 1)
                self._estop_press = 0
            flag.beat(self._cycle_started, int(self.supervisor.mode))

    # --- virtual time --------------------------------------------------------------------
    def run_for(self, seconds: float) -> None:
        """Virtual time: run cycles for ``seconds`` of loop time in the caller's thread."""
        if not self.virtual_time:
            raise RuntimeError("run_for needs virtual_time=True")
        if not (math.isfinite(seconds) and seconds >= 0):
            raise ValueError("seconds must be finite and >= 0")
        n = int(round(seconds * self.rate_hz))
        clock = time.perf_counter
        for _ in range(n):
            start = clock()
            self._cycle(0.0)
            self.backend.advance(self.dt)
            self._account(clock() - start, 0.0, False, start)
            self._t += self.dt

    # --- real time -----------------------------------------------------------------------
    def start(self) -> None:
        """Start the real-time thread."""
        if self.virtual_time:
            raise RuntimeError("a virtual-time loop runs through run_for()")
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_flag.clear()
        self._held.clear()
        self._thread = threading.Thread(target=self._thread_main, name="flexlab-loop", daemon=True)
        self._thread.start()
        if self._lifeline is not None:
            self._held.wait(1.0)  # the thread's first act (bounded: it never blocks long)

    def _thread_main(self) -> None:
        clock = time.monotonic
        period = self.dt
        spin = self.spin_s
        if self._lifeline is not None:
            self._lifeline.hold()
            self._held.set()
        t0 = clock()
        next_deadline = t0 + period
        try:
            while not self._stop_flag.is_set():
                remaining = next_deadline - clock()
                if remaining > spin:
                    time.sleep(remaining - spin)
                while clock() < next_deadline:
                    pass
                start = clock()
                self._t = next_deadline - t0 - period
                self._deadline = next_deadline
                self._cycle(start - next_deadline)
                end = clock()
                late = start - next_deadline
                next_deadline += period
                overran = end > next_deadline
                if overran:
                    next_deadline += math.ceil((end - next_deadline) / period) * period
                self._account(end - start, late, overran, start)
        except BaseException as exc:  # noqa: BLE001 - any escape → safe state
            self._backend_error = f"loop crashed: {type(exc).__name__}: {exc}"
            self.supervisor.fault(self._t, self._backend_error)
        finally:
            try:
                self.backend.deactivate()
            except Exception:  # noqa: BLE001
                pass

    def release_shared_memory(self) -> None:
        """Close (and, as their owner, unlink) the sample ring and the timing statistics."""
        self.ring.close()
        self._stats.close()

    def shutdown(self) -> None:
        """Stop the thread, write the safe command, deactivate and close the backend."""
        if self._closed:
            return
        self._stop_flag.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._closed = True
        try:
            self.backend.deactivate()
        except Exception:  # noqa: BLE001
            pass
        self.backend.close()

    def __enter__(self) -> ControlLoop:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()


class _Columns:
    """Column indices of the schema, looked up once (the cycle writes through them)."""

    def __init__(self, schema: SampleSchema) -> None:
        ix = schema.index
        self.t = ix["t"]
        self.hub_angle = ix["hub_angle"]
        self.hub_rate = ix["hub_rate"]
        self.tip_deflection = ix["tip_deflection"]
        self.tip_angle = ix["tip_angle"]
        self.root_moment = ix["root_moment"]
        self.strains = schema.strain_slice
        self.modal = schema.modal_slice
        self.torque = ix["torque"]
        self.torque_requested = ix["torque_requested"]
        self.reference = ix["reference"]
        self.reference_rate = ix["reference_rate"]
        self.mode = ix["mode"]
        self.exec_time = ix["exec_time"]
        self.period_error = ix["period_error"]
