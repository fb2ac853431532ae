"""The lab: the one object that owns the rig backend, the control loop, the recorder, the stream
hub, the operator lease and the 3D scene, and wires them together.

Processes and threads (all started by :meth:`Lab.start`, all stopped by :meth:`Lab.close`):

- the control loop — by default a ``controlcore.loop_process.LoopProcess`` pinned to the last
  CPU, else a ``ControlLoop`` thread in this process (``loop_runner="thread"``) — the only code
  that touches the backend and the controller; its samples come back through a ring buffer
  (shared memory for the process);
- the *pump* (``flexlab-pump``), ``stream_hz`` times a second: copies the rows the loop wrote
  since last time out of its ring buffer (never blocking it), appends the current run's rows to
  its CSV, hands the batch to the stream hub and the newest row to the 3D scene;
- a short-lived thread per finished run that computes its metrics.

REST handlers call the command methods here (thread-safe: they go through the loop's command
queue, applied at a cycle boundary). ``/api/simulate`` runs in a worker *process* by default, so
a long virtual-time experiment never competes with the control thread for the interpreter lock.

The pump reads one row behind the ring's write position: the loop publishes a row before it
patches in that cycle's execution time, so only rows older than the newest are final. That
way the stream, the CSV and ``/api/state`` all see exactly the same numbers.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import functools
import importlib.metadata
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from controlcore.loop import ControlLoop, LoopCommandError
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.safety import Mode
from hw.sim import ActuatorOptions, SimRig

from .config import Settings
from .errors import LabError
from .lease import LeaseManager
from .recorder import RunRecorder, json_safe, run_metrics
from .schemas import load_controllers
from .stream import StreamHub

__all__ = ["Lab", "SOFTWARE_VERSION", "build_sim", "sim_config", "run_simulation"]

log = logging.getLogger("flexlab.lab")

try:
    SOFTWARE_VERSION = importlib.metadata.version("flexlink-lab")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - running from a checkout
    SOFTWARE_VERSION = "0.0.0+checkout"

_PARAM_FIELDS = ("payload_mass", "payload_inertia", "hub_inertia", "hub_friction", "damping_ratios")
_ACTUATOR_FIELDS = ("coulomb_friction_nm", "backlash_rad", "delay_s")
_MAX_SIM_ROWS = 200_000
_MAX_SIM_PENDING = 4
#: Spin before each deadline in a loop process [s]: covers the median sleep overshoot
#: (~0.15 ms here) while leaving the core to others most of the period. Spinning the whole
#: period made the loop worse on a busy 2-core machine (the scheduler penalises a CPU hog).
_PROCESS_SPIN_S = 3e-4


@contextlib.contextmanager
def _children_ignore_sigint() -> Iterator[None]:
    """Processes spawned inside ignore Ctrl-C (an ignored signal survives exec).

    A terminal's Ctrl-C goes to the whole process group: the loop and simulation processes
    would die mid-cycle with a traceback while the server is still shutting down in order.
    They end when the server tells them to (or when it is gone). Main thread only; elsewhere
    this does nothing.
    """
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


# --- backends -----------------------------------------------------------------------------
def sim_config(backend: Any = None) -> dict[str, Any]:
    """The JSON-ready description of a simulated rig (the paper rig when ``backend`` is None)."""
    if backend is None:
        backend = SimRig(clock="virtual")
    actuator = getattr(backend, "actuator", None) or ActuatorOptions()
    return {
        "params": backend.params.to_dict(),
        "n_modes": int(backend.model.n_modes),
        "actuator": dataclasses.asdict(actuator),
        "gauge_noise_v": float(getattr(backend, "_gauge_noise_v", 0.0)),
        "gauge_offset_v": float(getattr(backend, "_gauge_offset_v", 0.0)),
        "seed": getattr(backend, "seed", 0),
    }


def build_sim(config: dict[str, Any], rate_hz: float, clock: str = "realtime") -> SimRig:
    """A SimRig from a ``sim_config`` dict. Raises ValueError for refused values."""
    return SimRig(
        FlexLinkParams.from_dict(dict(config["params"])),
        int(config["n_modes"]),
        dt=1.0 / rate_hz,
        clock=clock,  # type: ignore[arg-type]
        actuator=ActuatorOptions(**config["actuator"]),
        gauge_noise_v=float(config.get("gauge_noise_v", 0.0)),
        gauge_offset_v=float(config.get("gauge_offset_v", 0.0)),
        seed=config.get("seed", 0),
    )


def apply_model_update(config: dict[str, Any], changes: dict[str, Any]) -> dict[str, Any]:
    """A new ``sim_config`` with ``changes`` (ModelUpdate fields) applied; validated."""
    new = {
        **config,
        "params": dict(config["params"]),
        "actuator": dict(config["actuator"]),
    }
    for key, value in changes.items():
        if value is None:
            continue
        if key in _PARAM_FIELDS:
            new["params"][key] = tuple(value) if isinstance(value, list) else value
        elif key in _ACTUATOR_FIELDS:
            new["actuator"][key] = value
        elif key in ("n_modes", "gauge_noise_v"):
            new[key] = value
        else:
            raise LabError(422, "invalid", f"unknown model field {key!r}", key)
    try:  # let the physics classes check the combination
        FlexLinkParams.from_dict(dict(new["params"]))
        ActuatorOptions(**new["actuator"])
    except (ValueError, TypeError) as exc:
        field = next((k for k in changes if k in str(exc)), None)
        raise LabError(422, "invalid", str(exc), field) from exc
    return new


# --- virtual-time experiments (worker process) --------------------------------------------
def run_simulation(job: dict[str, Any]) -> dict[str, Any]:
    """Run one experiment in virtual time on a fresh SimRig + ControlLoop. Picklable in/out.

    ``job``: sim (a ``sim_config``), rate_hz, controller {name, gains}, reference (spec),
    duration_s, decimate, fields. Refusals come back as ``{"error": {code, message, field}}``.
    """
    started = time.perf_counter()
    load_controllers()
    rate = float(job["rate_hz"])
    duration = float(job["duration_s"])
    try:
        rig = build_sim(job["sim"], rate, "virtual")
        loop = ControlLoop(rig, rate_hz=rate, virtual_time=True, ring_seconds=duration + 1.0)
        ctrl = job["controller"]
        loop.set_controller(ctrl["name"], ctrl.get("gains") or {})
        loop.set_reference(job["reference"])
        info = loop.run(duration)
        loop.run_for(duration + 2.0 / rate)
    except LoopCommandError as exc:
        return {"error": {"code": exc.code, "message": exc.message, "field": exc.field}}
    except ValueError as exc:
        return {"error": {"code": "invalid", "message": str(exc), "field": None}}
    info = loop.run_info()
    start = int(info["start_seq"])
    end = info["end_seq"] if info["end_seq"] is not None else loop.ring.seq
    # The run's own cycles: from its first to the last one still RUNNING (the end row, the
    # first cycle after the run, is left out; transitions say how the run ended).
    rows, _ = loop.ring.read_since(start, max_rows=int(end) - start)
    status = loop.status()
    names = list(loop.layout.names)
    metrics = run_metrics(names, rows, status["reference"])
    keep = job.get("fields") or names
    rows = rows[:: int(job.get("decimate", 1))]
    signals: dict[str, list[float | None]] = {}
    for name in keep:
        column = rows[:, names.index(name)]
        if np.isfinite(column).all():
            signals[name] = column.tolist()
        else:
            signals[name] = [v if math.isfinite(v) else None for v in column.tolist()]
    loop.shutdown()
    return {
        "duration_s": duration,
        "rate_hz": rate,
        "decimate": int(job.get("decimate", 1)),
        "fields": keep,
        "signals": signals,
        "mode": status["mode"],
        "reason": status["reason"],
        "transitions": status["transitions"],
        "metrics": metrics,
        "controller": status["controller"],
        "reference": status["reference"],
        "model": job["sim"],
        "wall_time_s": time.perf_counter() - started,
    }


def _worker_init() -> None:
    """Simulation worker: below the server (and the loop) in the scheduler's eyes, warm, and
    gone as soon as the server process is (a pool worker would otherwise wait for work for
    ever after its parent was killed)."""
    try:
        os.nice(10)
    except OSError:
        pass
    parent = multiprocessing.parent_process()
    if parent is not None:

        def _exit_with_parent() -> None:
            parent.join()
            os._exit(0)

        threading.Thread(target=_exit_with_parent, name="parent-watch", daemon=True).start()
    load_controllers()


def _warm() -> bool:
    return True


class _Simulator:
    """Runs ``run_simulation`` in one spawned worker process (or in-process), bounded."""

    def __init__(self, *, in_process: bool, timeout_s: float) -> None:
        self.in_process = in_process
        self.timeout_s = timeout_s
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._pending = 0

    def _executor(self) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=1,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init,
            )
        return self._pool

    def prewarm(self) -> None:
        """Start the worker process now, so the first request does not wait for its imports."""
        if self.in_process:
            return
        with self._lock:
            self._executor().submit(_warm)

    def run(self, job: dict[str, Any]) -> dict[str, Any]:
        with self._lock:
            if self._pending >= _MAX_SIM_PENDING:
                raise LabError(503, "busy", "too many simulations queued; try again shortly")
            self._pending += 1
        try:
            if self.in_process:
                result = run_simulation(job)
            else:
                with self._lock, _children_ignore_sigint():
                    future = self._executor().submit(run_simulation, job)
                try:
                    result = future.result(timeout=self.timeout_s)
                except concurrent.futures.TimeoutError as exc:
                    self._kill()
                    raise LabError(
                        503, "timeout", f"simulation took over {self.timeout_s:g} s"
                    ) from exc
                except concurrent.futures.process.BrokenProcessPool as exc:
                    self._kill()
                    raise LabError(503, "unavailable", "the simulation worker died") from exc
        finally:
            with self._lock:
                self._pending -= 1
        if "error" in result:
            err = result["error"]
            raise LoopCommandError(err["code"], err["message"], err["field"])
        return result

    def _kill(self) -> None:
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is None:
            return
        # A running task cannot be cancelled: end the worker process (we started it).
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)

    def close(self) -> None:
        """End the worker at once: it holds nothing worth waiting for (a low-priority worker
        still importing on a busy machine could otherwise hold up shutdown for seconds)."""
        self._kill()


# --- the lab ------------------------------------------------------------------------------
class Lab:
    """Owner of backend, loop, recorder, stream, lease and scene. See the module docstring.

    ``loop`` may be given (tests); otherwise the settings choose a ``LoopProcess`` (default)
    or an in-process ``ControlLoop``. Both offer the same command methods and a ``ring``.
    """

    def __init__(self, settings: Settings, *, loop: Any = None) -> None:
        self.settings = settings
        load_controllers()
        self.started_at = time.monotonic()
        self.rate_hz = float(settings.rate_hz)
        self._sim_config = self._initial_sim_config() if settings.backend == "sim" else None
        if loop is None:
            with _children_ignore_sigint():
                loop = self._make_loop()
        self.loop = loop
        self.layout = self.loop.layout
        self.fields = list(self.layout.names)
        self._mode_col = self.layout.index["mode"]
        self._t_col = self.layout.index["t"]
        try:
            self.recorder = RunRecorder(settings.data_dir, self.fields)
        except OSError:
            self.loop.shutdown()  # do not leave a loop process behind a refused start
            raise
        self.stream = StreamHub(
            self.fields,
            queue_frames=settings.stream_queue_frames,
            max_clients=settings.stream_max_clients,
        )
        token = settings.lecturer_token.get_secret_value() if settings.lecturer_token else None
        self.lease = LeaseManager(settings.lease_ttl_s, lecturer_token=token)
        self.scene: Any = None
        self._sim = _Simulator(
            in_process=settings.simulate_in_process, timeout_s=settings.simulate_timeout_s
        )
        self._lock = threading.RLock()  # run start/finish, recorder, backend swaps
        self._status_cache: tuple[float, dict[str, Any]] | None = None
        self._pump_thread: threading.Thread | None = None
        self._pump_stop = threading.Event()
        self._ring = self.loop.ring
        self._stream_seq = 0
        self._last_scene = 0.0
        self._rec_t_start: float | None = None
        self._closed = False
        self.pump_ticks = 0
        self.pump_lost_rows = 0

    # --- construction --------------------------------------------------------------------
    def _initial_sim_config(self) -> dict[str, Any]:
        options = dict(self.settings.backend_options)
        config = sim_config(SimRig(clock="virtual"))
        config["params"].update(options.pop("params", {}))
        config["actuator"].update(options.pop("actuator", {}))
        for key in ("n_modes", "gauge_noise_v", "gauge_offset_v", "seed"):
            if key in options:
                config[key] = options.pop(key)
        if options:
            raise ValueError(f"unknown sim backend option(s): {', '.join(sorted(options))}")
        build_sim(config, self.rate_hz, "virtual")  # refuse bad values before anything starts
        return config

    def _backend_factory(self) -> Callable[[], Any]:
        """A picklable callable building the rig backend (run in the loop process)."""
        if self._sim_config is not None:
            return functools.partial(build_sim, self._sim_config, self.rate_hz, "realtime")
        import hw

        make_backend = getattr(hw, "make_backend", None)
        if make_backend is None:
            raise ValueError(f"backend {self.settings.backend!r} is not available")
        return functools.partial(
            make_backend, self.settings.backend, **self.settings.backend_options
        )

    def _make_loop(self) -> Any:
        s = self.settings
        factory = self._backend_factory()
        if s.loop_runner == "process":
            from controlcore.loop_process import LoopProcess

            spin = _PROCESS_SPIN_S if s.loop_spin_s is None else s.loop_spin_s
            return LoopProcess(
                factory,
                rate_hz=self.rate_hz,
                ring_seconds=s.ring_seconds,
                spin_s=spin,
                isolate_cpu=s.loop_isolate_cpu,
            )
        return ControlLoop(
            factory(),
            rate_hz=self.rate_hz,
            ring_seconds=s.ring_seconds,
            spin_s=s.loop_spin_s or 0.0,
        )

    # --- lifecycle -----------------------------------------------------------------------
    def start(self, *, scene: bool | None = None) -> None:
        """Start the control thread, the pump and (if wanted and available) the 3D scene."""
        if isinstance(self.loop, ControlLoop):
            # Python's 5 ms switch interval would let any busy thread delay a cycle by 5 ms.
            sys.setswitchinterval(self.settings.switch_interval_s)
            self.loop.start()
        self._stream_seq = self.loop.ring.seq
        want_scene = self.settings.viser if scene is None else scene
        if want_scene:
            self.scene = _start_scene(self.loop.model, self.settings)
        self._pump_stop.clear()
        self._pump_thread = threading.Thread(
            target=self._pump_main, name="flexlab-pump", daemon=True
        )
        self._pump_thread.start()
        if self.settings.simulate_prewarm:
            with _children_ignore_sigint():
                self._sim.prewarm()

    def close(self) -> None:
        """Stop everything; the loop writes the safe command and deactivates the backend."""
        if self._closed:
            return
        self._closed = True
        self._pump_stop.set()
        if self._pump_thread is not None:
            self._pump_thread.join(timeout=2.0)
        try:
            with self._lock:
                if self.recorder.active_id is not None:
                    try:
                        self.loop.stop()
                    except (LoopCommandError, RuntimeError):
                        pass
                    self._wait_rows(self.loop.ring.seq + 2, timeout=0.2)
                    self._record_step()
                    if self.recorder.active_id is not None:
                        self._finish_recording(None, "server shutdown")
        finally:
            self.loop.shutdown()
            self.recorder.join()
            if self.scene is not None:
                try:
                    self.scene.close()
                except Exception:  # noqa: BLE001 - shutting down anyway
                    log.exception("closing the 3D scene failed")
            self._sim.close()

    def _wait_rows(self, seq: int, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while self.loop.ring.seq < seq and time.monotonic() < deadline:
            time.sleep(0.001)

    # --- the pump ------------------------------------------------------------------------
    def _pump_main(self) -> None:
        period = 1.0 / self.settings.stream_hz
        deadline = time.monotonic()
        while not self._pump_stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                self._pump_stop.wait(delay)
            else:
                deadline = time.monotonic()
            try:
                self.pump_once()
            except Exception:  # noqa: BLE001 - the pump must never die
                log.exception("pump tick failed")

    def pump_once(self) -> None:
        """One pump tick: stream, record, show. Called by the pump thread."""
        ring = self.loop.ring
        if ring is not self._ring or ring.seq < self._stream_seq:
            # A new loop process (after its predecessor died): its ring starts again at 0.
            self._ring = ring
            self._stream_seq = 0
            with self._lock:
                if self.recorder.active_id is not None:
                    self._finish_recording(None, "control loop process restarted")
        complete = ring.seq - 1  # the newest row is not final yet (see module docstring)
        self.pump_ticks += 1
        if complete > self._stream_seq:
            rows, nxt = ring.read_since(self._stream_seq, max_rows=complete - self._stream_seq)
            first = nxt - rows.shape[0]
            if first > self._stream_seq:
                self.pump_lost_rows += first - self._stream_seq
            self._stream_seq = nxt
            if rows.shape[0]:
                self.stream.publish(rows, first)
                self._show(rows[-1])
        if self.recorder.active_id is not None:
            with self._lock:
                self._record_step()

    def _show(self, row: np.ndarray) -> None:
        scene = self.scene
        if scene is None:
            return
        now = time.monotonic()
        if now - self._last_scene < 1.0 / self.settings.scene_hz:
            return
        self._last_scene = now
        try:
            sample = self.layout.row_to_dict(row)
            scene.update(sample, sample["reference"])
        except Exception:  # noqa: BLE001 - the view is optional; never stop the pump
            log.exception("3D scene update failed; the scene is switched off")
            self.scene = None

    # --- recording (lock held) -----------------------------------------------------------
    def _record_step(self) -> None:
        """Append the run's new final rows; close the run at its first non-RUNNING row.

        The loop marks a run's end as the first row whose mode is not RUNNING (that row is
        its ``end_seq``), so the rows themselves say where the run stops, whichever runner
        holds the loop.
        """
        rec = self.recorder
        cursor = rec.active_next_seq
        if cursor is None:
            return
        ring = self.loop.ring
        limit = ring.seq - 1
        if limit <= cursor:
            return
        rows, nxt = ring.read_since(cursor, max_rows=limit - cursor)
        first = nxt - rows.shape[0]
        if rows.shape[0] == 0:
            return
        if self._rec_t_start is None:
            self._rec_t_start = float(rows[0, self._t_col])
        stopped = np.flatnonzero(rows[:, self._mode_col] != float(Mode.RUNNING))
        if stopped.size:
            rows = rows[: stopped[0] + 1]
        rec.append(rows, first)
        if stopped.size:
            self._finish_recording(first + int(stopped[0]))

    def _finish_recording(self, end_seq: int | None, forced_reason: str | None = None) -> None:
        try:
            status = self._status(fresh=True)
        except (LoopCommandError, RuntimeError):
            status = {"transitions": [], "reason": "", "mode": "", "timing": {}}
        t0 = self._rec_t_start if self._rec_t_start is not None else math.inf
        transitions = [tr for tr in status["transitions"] if tr["t"] >= t0 - 1e-9]
        ended = [tr for tr in transitions if tr["from"] == "RUNNING"]
        reason = forced_reason or (ended[0]["reason"] if ended else status["reason"])
        self.recorder.finish(
            {
                "end_seq": end_seq,
                "end_reason": reason,
                "mode_after": status["mode"],
                "transitions": transitions,
                "faults": [tr for tr in transitions if tr["to"] in ("FAULT", "ESTOP")],
                "loop_timing": status["timing"],
                "backend_error": status.get("backend_error", ""),
            }
        )
        self._rec_t_start = None

    def _flush_previous_run(self) -> None:
        """Before a new run: write the previous run's last rows and close it (lock held)."""
        if self.recorder.active_id is None:
            return
        self._wait_rows(self.loop.ring.seq + 2, timeout=0.2)
        self._record_step()
        if self.recorder.active_id is not None:
            self._finish_recording(None, "superseded by a new run")

    # --- reads ---------------------------------------------------------------------------
    def _status(self, *, fresh: bool = False) -> dict[str, Any]:
        """The loop's status, cached for a few ms (it is not free: timing percentiles)."""
        now = time.monotonic()
        cached = self._status_cache
        if not fresh and cached is not None and now - cached[0] < 0.05:
            return cached[1]
        status = self.loop.status()
        self._status_cache = (now, status)
        return status

    def _changed(self) -> None:
        self._status_cache = None

    def mode(self) -> str:
        """The supervisor mode of the newest sample (no call into the loop)."""
        row = self.loop.ring.latest()
        if row is None:
            return self._status()["mode"]
        try:
            return Mode(int(row[self._mode_col])).name
        except ValueError:
            return self._status()["mode"]

    def latest(self) -> tuple[int | None, dict[str, float | None] | None]:
        """Sequence number and values of the newest final sample."""
        ring = self.loop.ring
        seq = ring.seq - 2
        if seq < 0:
            return None, None
        rows, nxt = ring.read_since(seq, max_rows=1)
        if rows.shape[0] == 0:
            return None, None
        return nxt - 1, json_safe(self.layout.row_to_dict(rows[0]))

    def health(self) -> dict[str, Any]:
        return {
            "status": "ok",
            "version": SOFTWARE_VERSION,
            "backend": self.settings.backend,
            "mode": self.mode(),
            "uptime_s": time.monotonic() - self.started_at,
        }

    def state(self) -> dict[str, Any]:
        status = self._status()
        seq, sample = self.latest()
        newest = self.loop.ring.latest()
        lease = self.lease.current()
        return json_safe(
            {
                "mode": status["mode"],
                "reason": status["reason"],
                "sample": sample,
                "sample_seq": seq,
                "controller": status["controller"],
                "reference": status["reference"],
                "timing": status["timing"],
                "run": {**status["run"], "recorded_run_id": self.recorder.active_id},
                "transitions": status["transitions"][-20:],
                "backend": status["backend"],
                "lease": (
                    {"holder": lease.holder, "expires_in_s": lease.expires_in_s} if lease else None
                ),
                "stream": self.stream.stats(),
                "clock": {
                    "sample_t": float(newest[0]) if newest is not None else None,
                    "monotonic_s": time.monotonic(),
                },
            }
        )

    def controllers(self) -> list[dict[str, Any]]:
        classes = load_controllers()
        try:
            from controlcore.controllers import gain_schemas  # type: ignore[attr-defined]

            schemas = gain_schemas()
        except ImportError:
            schemas = {
                name: {"description": cls.description, "schema": cls.Gains.model_json_schema()}
                for name, cls in classes.items()
            }
        out = []
        for name in sorted(schemas):
            cls = classes.get(name)
            try:
                defaults = cls.Gains().model_dump() if cls is not None else {}
            except Exception:  # noqa: BLE001 - a gains model with required fields
                defaults = {}
            out.append(
                {
                    "name": name,
                    "description": schemas[name].get("description", ""),
                    "gains_schema": schemas[name].get("schema", {}),
                    "defaults": json_safe(defaults),
                }
            )
        return out

    def controller(self) -> dict[str, Any]:
        return json_safe(self._status()["controller"])

    def reference(self) -> dict[str, Any]:
        return json_safe(self._status()["reference"])

    def model(self) -> dict[str, Any]:
        cfg = self._sim_config
        out: dict[str, Any] = {
            "backend": self.settings.backend,
            "editable": cfg is not None,
            # A hardware rig is what the design model says it is.
            "params": cfg["params"] if cfg else self.loop.model.params.to_dict(),
            "design_model": self.loop.model.describe(),
        }
        if cfg is not None:
            plant = FlexLinkModel(FlexLinkParams.from_dict(dict(cfg["params"])), cfg["n_modes"])
            out.update(
                n_modes=cfg["n_modes"],
                actuator=cfg["actuator"],
                gauge_noise_v=cfg["gauge_noise_v"],
                plant=plant.describe(),
            )
        return json_safe(out)

    # --- commands ------------------------------------------------------------------------
    def set_controller(self, name: str, gains: dict[str, Any]) -> dict[str, Any]:
        self._changed()
        result = self.loop.set_controller(name, gains)
        self._changed()
        self.recorder.event("controller", seq=self.loop.ring.seq, **result)
        return json_safe(result)

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]:
        self._changed()
        result = self.loop.set_gains(gains)
        self._changed()
        self.recorder.event("gains", changed=gains, seq=self.loop.ring.seq, **result)
        return json_safe(result)

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        self._changed()
        result = self.loop.set_reference(spec)
        self._changed()
        self.recorder.event("reference", seq=self.loop.ring.seq, reference=result)
        return json_safe(result)

    def run(self, duration_s: float | None, operator: str | None = None) -> dict[str, Any]:
        """IDLE → RUNNING and start recording the run."""
        with self._lock:
            self._flush_previous_run()
            self._changed()
            info = self.loop.run(duration_s)
            status = self._status(fresh=True)
            self._rec_t_start = None
            run_id = self.recorder.start(
                {
                    "loop_run_id": info["id"],
                    "start_seq": info["start_seq"],
                    "duration_s": duration_s,
                    "operator": operator,
                    "controller": status["controller"],
                    "reference": status["reference"],
                    "model": self.model(),
                    "backend": status["backend"],
                    "rate_hz": self.rate_hz,
                    "limits": status["limits"],
                    "software_version": SOFTWARE_VERSION,
                    "loop_runner": type(self.loop).__name__,
                }
            )
        return {"mode": "RUNNING", "run_id": run_id, "loop_run": json_safe(info)}

    def stop(self) -> dict[str, Any]:
        self._changed()
        info = self.loop.stop()
        self._changed()
        return {"mode": self._status()["mode"], "run_id": self._last_run_id(), "loop_run": info}

    def estop(self) -> dict[str, Any]:
        self._changed()
        self.loop.estop()
        status = self._status(fresh=True)
        return {"mode": status["mode"], "reason": status["reason"]}

    def reset(self) -> dict[str, Any]:
        self._changed()
        self.loop.reset()
        status = self._status(fresh=True)
        return {"mode": status["mode"], "reason": status["reason"]}

    def _last_run_id(self) -> int | None:
        active = self.recorder.active_id
        if active is not None:
            return active
        return self.recorder.last_id

    def set_model(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Rebuild the simulated rig with ``changes`` (only while not running)."""
        with self._lock:
            if self._sim_config is None:
                raise LabError(409, "conflict", "the hardware rig's model cannot be changed")
            if self._status(fresh=True)["mode"] == "RUNNING":
                raise LabError(409, "conflict", "stop the run before changing the model")
            config = apply_model_update(self._sim_config, changes)
            try:
                build_sim(config, self.rate_hz, "virtual")
            except ValueError as exc:
                raise LabError(422, "invalid", str(exc)) from exc
            factory = functools.partial(build_sim, config, self.rate_hz, "realtime")
            self._changed()
            if isinstance(self.loop, ControlLoop):
                self.loop.replace_backend(factory())
            else:
                self.loop.replace_backend(factory)
            self._changed()
            self._sim_config = config
            if self.scene is not None and hasattr(self.scene, "set_model"):
                try:
                    self.scene.set_model(self.loop.model)
                except Exception:  # noqa: BLE001 - the view is optional
                    log.exception("3D scene could not take the new model")
        return self.model()

    def simulate(self, request: dict[str, Any]) -> dict[str, Any]:
        """The same experiment in virtual time on a copy of the rig (never the live one)."""
        duration = float(request["duration_s"])
        limit = self.settings.simulate_max_duration_s
        if duration > limit:
            raise LabError(
                422, "invalid", f"duration_s must be <= {limit:g} s on this server", "duration_s"
            )
        decimate = int(request.get("decimate") or 1)
        n_rows = duration * self.rate_hz / decimate
        if n_rows > _MAX_SIM_ROWS:
            raise LabError(
                422,
                "invalid",
                f"{n_rows:.0f} samples requested; at most {_MAX_SIM_ROWS}: raise decimate",
                "decimate",
            )
        fields = request.get("fields")
        if fields:
            for k, name in enumerate(fields):
                if name not in self.fields:
                    raise LabError(
                        422, "invalid", f"unknown field {name!r}; choose from {self.fields}",
                        f"fields.{k}",
                    )  # fmt: skip
        status = self._status()
        config = self._sim_config or sim_config(None)
        if request.get("model"):
            config = apply_model_update(config, request["model"])
        job = {
            "sim": json_safe(config),
            "rate_hz": self.rate_hz,
            "controller": request.get("controller") or status["controller"],
            "reference": request.get("reference") or status["reference"],
            "duration_s": duration,
            "decimate": decimate,
            "fields": fields,
        }
        return self._sim.run(job)


def _start_scene(model: FlexLinkModel, settings: Settings) -> Any:
    """The viser scene, or None when server/viz.py (or viser) is not available."""
    try:
        from . import viz
    except ImportError as exc:
        log.info("no 3D view: %s", exc)
        return None
    try:
        return viz.BeamScene(model, host=settings.viser_host, port=settings.viser_port)
    except Exception:  # noqa: BLE001 - the lab works without its 3D view
        log.exception("the 3D view failed to start; continuing without it")
        return None
