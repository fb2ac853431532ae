"""The fixed-rate control loop: read → estimate → control → supervise → write, every period.

``ControlLoop`` is the only thing that calls the backend's ``read``/``write`` and the
controller's ``update``. Other threads talk to it through commands (choose a controller, set
gains, set the reference, run, stop, e-stop, reset) that are validated in the caller's thread
and applied atomically at the next cycle boundary, and they read samples from its lock-free
``SampleRing``.

Two clocks, one cycle function:
- real time (``start()``): a dedicated thread scheduled on absolute deadlines
  t₀ + k·period (no drift). It sleeps until shortly before the deadline and, if asked
  (``spin_s``), spins the last fraction of a millisecond. A cycle that ends past the next
  deadline is an overrun; missed deadlines are skipped, never replayed in a burst.
- virtual time (``virtual_time=True``, ``run_for(seconds)``): the same cycle, as fast as the
  machine allows, advancing the backend's clock one period per cycle. Offline experiments are
  therefore the same code as the live rig.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .estimation import Estimator
from .model import FlexLinkModel
from .params import FlexLinkParams
from .ring import SampleRing
from .safety import Mode, SafetyLimits, Supervisor
from .signals import Measurement, RefSample, SampleLayout

__all__ = ["ControlLoop", "LoopCommandError", "DEFAULT_CONTROLLER", "DEFAULT_REFERENCE"]

DEFAULT_CONTROLLER: dict[str, Any] = {"name": "joint_pd", "gains": {}}
DEFAULT_REFERENCE: dict[str, Any] = {"kind": "step", "amplitude": 0.0}
_STATS_WINDOW = 60_000  # cycles kept for the timing percentiles (60 s at 1 kHz)


class LoopCommandError(Exception):
    """A command was refused. ``code``: "conflict" (wrong mode), "invalid" (bad value,
    ``field`` names it) or "not_found" (unknown name)."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.field = field


def _validation_error(exc: Exception, prefix: str) -> LoopCommandError:
    """A pydantic ValidationError (or ValueError) as an 'invalid' command error naming the field."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        first = errors()[0]
        loc = ".".join(str(p) for p in first.get("loc", ()))
        field = f"{prefix}.{loc}" if loc else prefix
        return LoopCommandError("invalid", f"{field}: {first.get('msg', str(exc))}", field)
    return LoopCommandError("invalid", f"{prefix}: {exc}", prefix)


class LoopStats:
    """Rolling timing statistics of the last cycles, one row per cycle in a ``SampleRing``.

    Row: (period error [s], execution time [s], cycles so far, overruns so far, status
    version = commands applied + supervisor transitions, which tells a reader whether the rest
    of the status can have changed without asking the loop). The loop writes; any thread — or,
    with ``shared=True``, any process — summarises, so a ``LoopProcess`` parent computes the
    percentiles itself instead of making the loop's process hold its GIL for them (over 60,000
    cycles they take milliseconds).
    """

    WIDTH = 5

    def __init__(self, shared: bool = False, ring: SampleRing | None = None) -> None:
        self.ring = ring or SampleRing(_STATS_WINDOW + 8, self.WIDTH, shared=shared)
        self._row = np.zeros(self.WIDTH)
        self.overruns = 0

    @classmethod
    def attach(cls, shm_name: str) -> LoopStats:
        return cls(ring=SampleRing.attach(shm_name, _STATS_WINDOW + 8, cls.WIDTH))

    def record(
        self, period_error: float, exec_time: float, overran: bool, version: int = 0
    ) -> None:
        if overran:
            self.overruns += 1
        row = self._row
        row[0] = period_error
        row[1] = exec_time
        row[2] = self.ring.seq + 1
        row[3] = self.overruns
        row[4] = version
        self.ring.append(row)

    def version(self) -> int:
        """Status version of the newest cycle (-1 before the first)."""
        row = self.ring.latest()
        return -1 if row is None else int(row[4])

    def summary(self, rate_hz: float) -> dict[str, float]:
        rows, cycles = self.ring.read_since(self.ring.seq - _STATS_WINDOW)
        out: dict[str, float] = {
            "rate_hz": rate_hz,
            "cycles": int(rows[-1, 2]) if len(rows) else cycles,
            "overruns": int(rows[-1, 3]) if len(rows) else 0,
        }
        if len(rows) == 0:
            for key in ("period_error", "exec_time"):
                for q in ("p50", "p99", "max"):
                    out[f"{key}_{q}_s"] = 0.0
            return out
        pe = np.abs(rows[:, 0])
        ex = rows[:, 1]
        p50, p99 = np.percentile(pe, (50, 99))
        out["period_error_p50_s"] = float(p50)
        out["period_error_p99_s"] = float(p99)
        out["period_error_max_s"] = float(pe.max())
        p50, p99 = np.percentile(ex, (50, 99))
        out["exec_time_p50_s"] = float(p50)
        out["exec_time_p99_s"] = float(p99)
        out["exec_time_max_s"] = float(ex.max())
        return out

    def close(self) -> None:
        self.ring.close()


class ControlLoop:
    """Runs one backend with one controller at a fixed rate.

    Parameters
    ----------
    backend:
        A ``hw.base.HardwareBackend`` (configured here if it is not yet).
    model:
        The design model the estimator and controllers use (what the rig is believed to be).
        Default: the backend's ``params`` (or the paper rig) with 3 modes.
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
        Optional shared flag (``.value``) checked at the top of every cycle: a nonzero value
        e-stops in that cycle without going through the command queue.
    """

    def __init__(
        self,
        backend,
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
    ) -> None:
        if not (math.isfinite(rate_hz) and 1.0 <= rate_hz <= 20_000.0):
            raise ValueError(f"rate_hz must be in [1, 20000], got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.dt = 1.0 / self.rate_hz
        self.virtual_time = virtual_time
        self.spin_s = float(spin_s)
        #: an object with an int ``.value`` (e.g. multiprocessing.Value): nonzero → e-stop
        self._estop_flag = estop_flag
        self.backend = backend
        if backend.state.value == "unconfigured":
            backend.configure()
        caps = backend.capabilities
        params: FlexLinkParams = getattr(backend, "params", None) or FlexLinkParams.paper()
        self.model = model or FlexLinkModel(params, min(3, caps.n_gauges))
        self.estimator = Estimator(self.model, self.dt)
        self.layout = SampleLayout(caps.n_gauges, self.estimator.n_modal)
        self.ring = SampleRing(
            max(16, int(ring_seconds * self.rate_hz)), self.layout.width, shared=shared_ring
        )
        self.limits = limits or SafetyLimits(torque_limit_nm=caps.torque_limit_nm)
        self.supervisor = Supervisor(self.limits)
        self._stats = LoopStats(shared=shared_ring)
        self._row = np.zeros(self.layout.width)
        self._idx = self.layout.index
        # Command queue: closures applied at the next cycle boundary in the loop thread.
        self._commands: collections.deque[tuple[Callable[[], Any], dict]] = collections.deque()
        self._commands_applied = 0
        self._thread: threading.Thread | None = None
        self._stop_flag = threading.Event()
        self._closed = False
        self._t = 0.0  # loop time [s]
        self._last_torque = 0.0
        self._last_ref = RefSample()
        self._last_reading_t: float | None = None
        self._same_reading = 0
        self._run = {"id": 0, "start_seq": 0, "end_seq": None, "duration_s": None, "t0": 0.0}
        self._run_count = 0
        self._backend_error = ""
        ctrl_spec = controller or DEFAULT_CONTROLLER
        self._controller_spec: dict[str, Any] = {}
        self._controller = self._build_controller(ctrl_spec["name"], ctrl_spec.get("gains", {}))
        self._controller_spec = {
            "name": ctrl_spec["name"],
            "gains": self._controller.gains.model_dump(),
        }
        ref_spec = reference or DEFAULT_REFERENCE
        self._reference, self._reference_spec = self._build_reference(ref_spec)

    # --- building blocks (caller's thread) -----------------------------------------------
    def _build_controller(self, name: str, gains: dict[str, Any]):
        from .controllers import controller_classes

        classes = controller_classes()
        if not isinstance(name, str) or name not in classes:
            raise LoopCommandError(
                "not_found", f"unknown controller {name!r}; choose from {sorted(classes)}", "name"
            )
        if not isinstance(gains, dict):
            raise LoopCommandError("invalid", "gains must be an object", "gains")
        cls = classes[name]
        try:
            return cls(self.model, self.dt, cls.Gains.model_validate(gains))
        except LoopCommandError:
            raise
        except Exception as exc:  # pydantic.ValidationError or a design failure
            raise _validation_error(exc, "gains") from exc

    def _build_reference(self, spec: dict[str, Any]):
        from .references import make_reference

        if not isinstance(spec, dict):
            raise LoopCommandError("invalid", "reference must be an object", "reference")
        try:
            ref = make_reference(spec, model=self.model, loop_rate_hz=self.rate_hz)
        except KeyError as exc:
            raise LoopCommandError("not_found", str(exc).strip("'\""), "kind") from exc
        except Exception as exc:
            raise _validation_error(exc, "reference") from exc
        clean = spec.model_dump() if hasattr(spec, "model_dump") else dict(spec)
        if hasattr(ref, "spec"):
            clean = ref.spec
        return ref, clean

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

    def _apply_commands(self) -> None:
        while self._commands:
            apply, box = self._commands.popleft()
            try:
                box["result"] = apply()
            except Exception as exc:  # noqa: BLE001 - handed back to the caller
                box["error"] = exc
            self._commands_applied += 1
            box["done"].set()

    def set_controller(self, name: str, gains: dict[str, Any] | None = None) -> dict[str, Any]:
        """Choose a controller; while running the switch is bumpless."""
        new = self._build_controller(name, gains or {})

        def apply() -> dict[str, Any]:
            if self.supervisor.mode is Mode.RUNNING:
                new.bumpless_from(self.estimator.measurement, self._last_ref, self._last_torque)
            self._controller = new
            self._controller_spec = {"name": name, "gains": new.gains.model_dump()}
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
            raise _validation_error(exc, "gains") from exc

        def apply() -> dict[str, Any]:
            if self._controller is not ctrl:
                raise LoopCommandError("conflict", "the controller changed meanwhile")
            commit()
            self._controller_spec = {"name": ctrl.name, "gains": ctrl.gains.model_dump()}
            return dict(self._controller_spec)

        return self._submit(apply)

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        ref, clean = self._build_reference(spec)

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
            sup = self.supervisor
            if sup.mode is Mode.RUNNING:
                raise LoopCommandError("conflict", "already running")
            if sup.mode in (Mode.FAULT, Mode.ESTOP):
                raise LoopCommandError(
                    "conflict", f"in {sup.mode.name} ({sup.reason}); reset first"
                )
            try:
                self.backend.activate()
            except Exception as exc:
                sup.fault(self._t, f"backend: {exc}")
                raise LoopCommandError("conflict", f"backend cannot activate: {exc}") from exc
            self._controller.reset()
            sup.start(self._t)
            self._run_count += 1
            self._run = {
                "id": self._run_count,
                "start_seq": self.ring.seq,
                "end_seq": None,
                "duration_s": duration_s,
                "t0": self._t,
            }
            return self.run_info()

        return self._submit(apply)

    def stop(self) -> dict[str, Any]:
        def apply() -> dict[str, Any]:
            self.supervisor.stop(self._t, "stop")
            self._after_supervision()
            return self.run_info()

        return self._submit(apply)

    def estop(self) -> dict[str, Any]:
        """Emergency stop: zero torque now, latched until reset(). Always accepted."""

        def apply() -> dict[str, Any]:
            self.supervisor.estop(self._t)
            self._after_supervision()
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
            except Exception:  # noqa: BLE001 - the device watchdog covers a dead link
                pass
            return {"mode": "ESTOP"}

    def reset(self) -> dict[str, Any]:
        """FAULT/ESTOP → IDLE; reconfigures a backend that is in ERROR."""

        def apply() -> dict[str, Any]:
            if self.backend.state.value == "error":
                try:
                    self.backend.configure()
                except Exception as exc:
                    raise LoopCommandError("conflict", f"backend still failing: {exc}") from exc
                self._backend_error = ""
            self.supervisor.reset(self._t)
            self.estimator.reset()
            self._same_reading = 0
            return {"mode": self.supervisor.mode.name}

        return self._submit(apply)

    def replace_backend(self, backend) -> dict[str, Any]:
        """Swap the backend (e.g. a sim rig with new parameters); only while not RUNNING."""

        def apply() -> dict[str, Any]:
            if self.supervisor.mode is Mode.RUNNING:
                raise LoopCommandError("conflict", "cannot change the rig while running")
            if backend.state.value == "unconfigured":
                backend.configure()
            if backend.capabilities.n_gauges != self.layout.n_gauges:
                raise LoopCommandError("invalid", "the new backend has another number of gauges")
            old = self.backend
            self.backend = backend
            params = getattr(backend, "params", None)
            if params is not None:
                self.model = FlexLinkModel(params, self.model.n_modes)
                self.estimator = Estimator(self.model, self.dt)
                name = self._controller_spec["name"]
                self._controller = self._build_controller(name, self._controller_spec["gains"])
            self._last_reading_t = None
            old.close()
            return {"backend": backend.capabilities.to_dict()}

        return self._submit(apply)

    # --- status (any thread) -------------------------------------------------------------
    def run_info(self) -> dict[str, Any]:
        return {k: v for k, v in self._run.items() if k != "t0"}

    @property
    def stats_shm_name(self) -> str | None:
        """Shared-memory name of the timing statistics (``shared_ring=True``), else None."""
        return self._stats.ring.shm_name

    def status(self, timing: bool = True) -> dict[str, Any]:
        """Mode, controller, reference, run, backend, limits and (``timing``) loop timing."""
        sup = self.supervisor
        return {
            "mode": sup.mode.name,
            "reason": sup.reason,
            "controller": dict(self._controller_spec),
            "reference": dict(self._reference_spec),
            "timing": self._stats.summary(self.rate_hz) if timing else {},
            "transitions": [tr.to_dict() for tr in list(sup.transitions)],
            "run": self.run_info(),
            "backend": {**self.backend.capabilities.to_dict(), "state": self.backend.state.value},
            "backend_error": self._backend_error,
            "limits": self.limits.to_dict(),
            "t": self._t,
            "virtual_time": self.virtual_time,
        }

    @property
    def mode(self) -> Mode:
        return self.supervisor.mode

    @property
    def controller(self):
        return self._controller

    # --- the cycle (loop thread) ---------------------------------------------------------
    def _after_supervision(self) -> None:
        """Leave ACTIVE when the supervisor left RUNNING (writes the safe command)."""
        if self.supervisor.mode is not Mode.RUNNING:
            if self._run["end_seq"] is None and self._run["id"] > 0:
                self._run["end_seq"] = self.ring.seq
            if self.backend.state.value == "active":
                try:
                    self.backend.deactivate()
                except Exception as exc:  # noqa: BLE001
                    self._backend_error = str(exc)

    def _cycle(self, period_error: float, started: float) -> None:
        """One cycle at loop time self._t; ``started`` is its perf_counter start. Real-time path."""
        flag = self._estop_flag
        if flag is not None and flag.value:
            # Out-of-band e-stop (set by another process without waiting for a command slot).
            flag.value = 0
            self.supervisor.estop(self._t, "emergency stop")
        self._apply_commands()
        sup = self.supervisor
        t = self._t
        m: Measurement = self.estimator.measurement
        try:
            reading = self.backend.read()
        except Exception as exc:  # noqa: BLE001 - any backend failure → FAULT, safe state
            if not self._backend_error:
                self._backend_error = f"{type(exc).__name__}: {exc}"
            sup.fault(t, f"backend: {self._backend_error}")
            m.valid = False
            reading = None
        if reading is not None:
            m = self.estimator.update(reading)
            if self._last_reading_t is not None and reading.t == self._last_reading_t:
                self._same_reading += 1
                if self._same_reading > self.limits.stale_periods:
                    m.valid = False
            else:
                self._same_reading = 0
            self._last_reading_t = reading.t
        running = sup.mode is Mode.RUNNING
        t_run = t - self._run["t0"]
        ref = self._reference.evaluate(t_run if running else 0.0)
        wanted = 0.0
        if running:
            duration = self._run["duration_s"]
            if duration is not None and t_run >= duration - 1e-9:
                sup.stop(t, "run complete")
                running = False
            else:
                try:
                    wanted = float(self._controller.update(m, ref))
                except Exception as exc:  # noqa: BLE001
                    sup.fault(t, f"controller error: {type(exc).__name__}: {exc}")
                    wanted = 0.0
        torque = sup.check(t, m, wanted) if running else 0.0
        if sup.mode is Mode.RUNNING:
            try:
                self.backend.write(torque)
            except Exception as exc:  # noqa: BLE001
                self._backend_error = f"{type(exc).__name__}: {exc}"
                sup.fault(t, f"backend: {self._backend_error}")
                torque = 0.0
        if sup.mode is not Mode.RUNNING:
            torque = 0.0
            self._after_supervision()
        self._last_torque = torque
        self._last_ref = ref
        self._write_sample(m, ref, wanted, torque, period_error)

    def _write_sample(
        self, m: Measurement, ref: RefSample, wanted: float, torque: float, pe: float
    ):
        row, ix, lay = self._row, self._idx, self.layout
        row[0] = self._t
        row[1] = m.hub_angle
        row[2] = m.hub_rate
        row[3] = m.tip_deflection
        row[4] = m.tip_angle
        row[5] = m.root_moment
        row[lay.strain_slice] = m.strains
        row[lay.modal_slice] = m.modal
        row[ix["torque"]] = torque
        row[ix["torque_requested"]] = wanted
        row[ix["reference"]] = ref.value
        row[ix["reference_rate"]] = ref.rate
        row[ix["mode"]] = int(self.supervisor.mode)
        row[ix["period_error"]] = pe
        self.ring.append(row)

    def _finish_cycle(self, exec_time: float, period_error: float, overran: bool) -> None:
        # exec_time of this cycle is only known after the row was written: patch it in.
        self.ring._rows[(self.ring.seq - 1) % self.ring.capacity, self._idx["exec_time"]] = (
            exec_time
        )
        version = self._commands_applied + self.supervisor.transition_count
        self._stats.record(period_error, exec_time, overran, version)
        self.supervisor.record_cycle(self._t, overran)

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
            self._cycle(0.0, start)
            self.backend.advance(self.dt)
            self._finish_cycle(clock() - start, 0.0, False)
            self._t += self.dt

    # --- real time -----------------------------------------------------------------------
    def start(self) -> None:
        """Start the real-time thread."""
        if self.virtual_time:
            raise RuntimeError("a virtual-time loop runs through run_for()")
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop_flag.clear()
        self._thread = threading.Thread(target=self._thread_main, name="flexlab-loop", daemon=True)
        self._thread.start()

    def _thread_main(self) -> None:
        clock = time.monotonic
        period = self.dt
        spin = self.spin_s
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
                period_error = start - next_deadline
                self._t = next_deadline - t0 - period
                self._cycle(period_error, time.perf_counter())
                end = clock()
                next_deadline += period
                overran = end > next_deadline
                if overran:
                    missed = math.ceil((end - next_deadline) / period)
                    next_deadline += missed * period
                self._finish_cycle(end - start, period_error, overran)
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
