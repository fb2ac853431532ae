"""The lab: the facade the routers call, over the server's rooms.

    rig.Rig              which backend, the simulated rig's configuration, backend factories
    status.Status        the loop's status, one shape alive or dead; 503 loop_down
    recording.Recording  the recording protocol (limits, files before the loop, run end)
    pump.Pump            ring → stream, 3D scene, recording (the ``flexlab-pump`` thread)
    simulation.Simulator ``/api/simulate`` in a worker process
    stream.StreamHub     websocket fan-out;  recorder.RunRecorder  runs on disk
    lease.LeaseManager   the operator lease

The control loop — by default a ``controlcore.loop_process.LoopProcess`` pinned to the last CPU,
else a ``ControlLoop`` thread in this process (``loop_runner="thread"``) — is the only code that
touches the backend and the controller; commands reach it through its command queue (applied
at a cycle boundary), samples come back through its ring buffer.
"""

from __future__ import annotations

import importlib.metadata
import json
import logging
import math
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from controlcore.controllers import gain_schemas
from controlcore.controllers.choice import ControllerChoice
from controlcore.loop import ControlLoop, LoopCommandError
from controlcore.loop_process import LoopProcess
from controlcore.margins import margins
from controlcore.model import FlexLinkModel
from controlcore.safety import SafetyLimits
from controlcore.simrig import SimRigConfig

from . import viz
from .config import Settings
from .errors import LabError
from .lease import LeaseManager
from .pump import Pump
from .recorder import RunRecorder, json_safe
from .recording import Recording
from .rig import Rig
from .run_data import ensure_sidecar
from .simulation import Simulator, children_ignore_sigint
from .status import Status
from .stream import StreamHub

__all__ = ["Lab", "SOFTWARE_VERSION"]

log = logging.getLogger("flexlab.lab")

try:
    SOFTWARE_VERSION = importlib.metadata.version("flexlink-lab")
except importlib.metadata.PackageNotFoundError:  # pragma: no cover - running from a checkout
    SOFTWARE_VERSION = "0.0.0+checkout"

#: Spin before each deadline in a loop process [s]: covers the median sleep overshoot
#: (~0.15 ms here) while leaving the core to others most of the period. Spinning the whole
#: period made the loop worse on a busy 2-core machine (the scheduler penalises a CPU hog).
_PROCESS_SPIN_S = 3e-4
_BEST_EFFORT_STALL_S = 0.05  # [s] a simulated rig's loop with no CPU of its own
_SCENE_RETRY_S = 5.0  # [s] between attempts to restart a dead 3D view process


class Lab:
    """Owner of the loop and the rooms; every REST handler calls one method here."""

    def __init__(self, settings: Settings, *, loop: Any = None) -> None:
        self.settings = settings
        self.started_at = time.monotonic()
        self.rate_hz = float(settings.rate_hz)
        self.rig = Rig(settings)
        if loop is None:
            with children_ignore_sigint():
                loop = self._make_loop()
        self.loop = loop
        self.schema = loop.schema
        self.fields = list(self.schema.names)
        self.status = Status(loop)
        try:
            self.recorder = RunRecorder(
                settings.data_dir,
                [(c.name, c.unit) for c in self.schema.columns],
                schema=self.schema.to_json(),
                rate_hz=self.rate_hz,
                on_closed=ensure_sidecar,
            )
        except OSError:
            loop.shutdown()  # do not leave a loop process behind a refused start
            raise
        self.stream = StreamHub(
            self.fields,
            queue_frames=settings.stream_queue_frames,
            max_clients=settings.stream_max_clients,
            idle_s=settings.ws_idle_s,
        )
        token = settings.lecturer_token.get_secret_value() if settings.lecturer_token else None
        self.lease = LeaseManager(settings.lease_ttl_s, lecturer_token=token)
        self.recording = Recording(
            self.recorder,
            self.status,
            mode_col=self.schema.index["mode"],
            rate_hz=self.rate_hz,
            run_max_s=settings.run_max_s,
            data_max_bytes=settings.data_max_bytes,
        )
        self.scene: viz.SceneView | None = None
        self._scene_ring: Any = None  # the ring a scene process reads (None: in-process)
        self._scene_ring_lock = threading.Lock()
        self._scene_revived_at = -math.inf  # [s, monotonic] the last restart of its process
        self.pump = Pump(
            self.status,
            self.stream,
            self.recording,
            stream_hz=settings.stream_hz,
            scene_hz=settings.scene_hz,
        )
        self.sim = Simulator(
            in_process=settings.simulate_in_process,
            timeout_s=settings.simulate_timeout_s,
            max_duration_s=settings.simulate_max_duration_s,
            rate_hz=self.rate_hz,
        )
        #: Called with (run_id, operator) after every run start (the class queue's hook).
        self.run_listeners: list[Callable[[int, str | None], None]] = []
        self._margins_cache: dict[str, Any] = {}
        self._closed = False

    def _limits(self) -> SafetyLimits | None:
        """The loop's limits when the settings change them (else the loop's defaults)."""
        overrides = self.settings.loop_limits
        torque = self.rig.torque_limit_nm()
        if not overrides or torque is None:
            return None
        return SafetyLimits(torque_limit_nm=torque, **overrides)

    def _make_loop(self) -> Any:
        s = self.settings
        factory = self.rig.factory()
        if s.loop_runner == "process":
            spin = _PROCESS_SPIN_S if s.loop_spin_s is None else s.loop_spin_s
            return LoopProcess(
                factory,
                rate_hz=self.rate_hz,
                ring_seconds=s.ring_seconds,
                spin_s=spin,
                isolate_cpu=s.loop_isolate_cpu,
                limits=self._limits(),
                estop_listen=(s.host, s.estop_port),
                # Without a CPU of its own, the simulated rig (lockstep: a late cycle slows
                # its time, it invents no physics) tolerates stalls up to the device
                # watchdog's 50 ms; a physical rig keeps the shipped limit.
                best_effort_stall_s=_BEST_EFFORT_STALL_S if s.backend == "sim" else None,
            )
        return ControlLoop(
            factory(),
            rate_hz=self.rate_hz,
            ring_seconds=s.ring_seconds,
            spin_s=s.loop_spin_s or 0,
            limits=self._limits(),
        )

    # --- lifecycle -----------------------------------------------------------------------
    def start(self, *, scene: bool | None = None) -> None:
        """Start the control thread (thread runner), the pump and the 3D scene (if wanted)."""
        # Python's 5 ms switch interval lets any busy thread (a closing run's parse, the
        # scene) keep the event loop, and a loop thread of this process, waiting 5 ms per
        # turn; at 0.5 ms a request at a run's close waited 15-21 ms, not 22-38.
        sys.setswitchinterval(self.settings.switch_interval_s)
        if isinstance(self.loop, ControlLoop):  # a thread of this process: start it here
            self.loop.start()
        if self.settings.viser if scene is None else scene:
            self._scene_columns = viz.SceneColumns.from_schema(self.schema)
            self.scene = self._start_scene()
            if isinstance(self.scene, viz.SceneProcess):
                self.pump.show = self._follow_ring  # it reads the ring; only a new one matters
            elif self.scene is not None:
                self.pump.show = self._show
        self.pump.start()
        if self.settings.simulate_prewarm:
            self.sim.prewarm()

    def _start_scene(self) -> viz.SceneView | None:
        """The scene in its own process when ``scene_process`` is on and the loop's ring is
        shared memory; else (or if the child cannot start) in this process."""
        s = self.settings
        ring = self.loop.ring
        shared = isinstance(self.loop, LoopProcess) and ring.shm_name is not None
        if s.scene_process and not shared:
            log.warning("scene_process needs the process loop runner; the 3D view runs here")
        elif s.scene_process:
            try:
                with children_ignore_sigint():
                    scene = viz.SceneProcess(
                        self.loop.model,
                        viz.RingRef.of(ring),
                        self._scene_columns,
                        host=s.viser_host,
                        port=s.viser_port,
                        rate_hz=s.scene_hz,
                    )
            except Exception:  # noqa: BLE001 - the in-process scene still serves the view
                log.exception("the 3D view's process failed to start; drawing it in the server")
            else:
                self._scene_ring = ring
                log.info("the 3D view runs in its own process (pid %s)", scene.pid)
                return scene
        return _start_scene(self.loop.model, s)

    def _show(self, row: np.ndarray) -> None:
        self.scene.show_row(row, self._scene_columns)

    def _follow_ring(self, _row: np.ndarray | None = None) -> None:
        """Point a scene process at the loop's ring when the loop was rebuilt (a restarted
        loop process has a new ring), and start a new one if it died; called by the pump
        with each shown row and by reset."""
        if not isinstance(self.scene, viz.SceneProcess):
            return
        if not self.scene.alive:
            self._revive_scene(self.scene)
            return
        ring = self.loop.ring
        if ring is self._scene_ring:
            return
        with self._scene_ring_lock:
            if ring is not self._scene_ring:
                self.scene.feed_from(viz.RingRef.of(ring))
                self._scene_ring = ring

    def _revive_scene(self, scene: viz.SceneProcess) -> None:
        """A dead scene process is replaced in a thread of its own (starting one takes a
        second or two; the pump must not wait), at most once per ``_SCENE_RETRY_S``."""
        now = time.monotonic()
        if self._closed or now - self._scene_revived_at < _SCENE_RETRY_S:
            return
        self._scene_revived_at = now

        def revive() -> None:
            log.error("the 3D view's process died (code %s); starting a new one", scene.exitcode)
            try:
                with children_ignore_sigint():
                    if scene.revive():
                        log.info("the 3D view runs again (pid %s)", scene.pid)
            except Exception:  # noqa: BLE001 - tried again after _SCENE_RETRY_S
                log.exception("restarting the 3D view's process failed")

        threading.Thread(target=revive, name="flexlab-scene-revive", daemon=True).start()

    def close(self) -> None:
        """Stop everything; the loop writes the safe command and deactivates the backend."""
        if self._closed:
            return
        self._closed = True
        self.pump.stop()
        try:
            with self.recording.lock:
                if self.recorder.active_id is not None and self.status.alive:
                    try:
                        self.loop.stop()
                    except (LoopCommandError, RuntimeError):
                        pass
                    self.pump.drain()
                self.recording.close(None, "server shutdown")
        finally:
            self.loop.shutdown()
            self.recorder.join()
            if self.scene is not None:
                try:
                    self.scene.close()
                except Exception:  # noqa: BLE001 - shutting down anyway
                    log.exception("closing the 3D scene failed")
            self.sim.close()

    # --- reads ---------------------------------------------------------------------------
    def mode(self) -> str:
        return self.status.get()["mode"]

    def latest(self) -> tuple[int | None, dict[str, float | None] | None]:
        """Sequence number and values of the newest final sample."""
        if not self.status.alive:
            return None, None
        seq = self.pump.final_seq() - 1
        if seq < 0:
            return None, None
        rows, nxt = self.loop.ring.read_since(seq, max_rows=1)
        if rows.shape[0] == 0:
            return None, None
        return nxt - 1, json_safe(self.schema.row_to_dict(rows[0]))

    def health(self, host: str | None = None) -> dict[str, Any]:
        """Never waits on the loop, a lock or the database (``Status.quick``): shared memory
        only. ``host``: the name the caller reached us by, for the E-STOP URL."""
        status = self.status.quick()
        word = "ok" if status["alive"] else "loop_down"
        if status["alive"] and status.get("stalled"):
            word = "stalled"
        estop_url = getattr(self.loop, "estop_url", lambda _h: None)(host)
        return {
            "status": word,
            "version": SOFTWARE_VERSION,
            "backend": self.settings.backend,
            "mode": status["mode"],
            "reason": status["reason"],
            "loop_alive": status["alive"],
            "loop_cycle_age_s": status.get("cycle_age_s", 0.0),
            "uptime_s": time.monotonic() - self.started_at,
            "loop_cpu": status.get("realtime", {}).get("cpu"),
            "loop_cpu_note": status.get("realtime", {}).get("note", ""),
            "loop_isolation": status.get("realtime", {}).get("isolation"),
            "estop": {"http": estop_url, "api": "/api/estop"},
        }

    def state(self) -> dict[str, Any]:
        status = self.status.get()
        seq, sample = self.latest()
        lease = self.lease.current()
        return json_safe(
            {
                "mode": status["mode"],
                "reason": status["reason"],
                "loop_alive": status["alive"],
                "sample": sample,
                "sample_seq": seq,
                "controller": status["controller"],
                "reference": status["reference"],
                "timing": status["timing"],
                "run": {**status["run"], "recorded_run_id": self.recorder.active_id},
                "recording": {
                    "run_id": self.recorder.active_id,
                    "error": self.recorder.active_error or self.recording.last_error,
                },
                "transitions": status["transitions"][-20:],
                "backend": status["backend"],
                "lease": (
                    {"holder": lease.holder, "expires_in_s": lease.expires_in_s} if lease else None
                ),
                "stream": self.stream.stats(),
                "clock": {
                    "sample_t": sample["t"] if sample else None,
                    "monotonic_s": time.monotonic(),
                    # loop seconds per wall second: < 1 when a loaded machine slows the
                    # lockstep sim rig (it never jumps ahead with a stale torque)
                    "realtime_factor": status.get("realtime_factor"),
                },
            }
        )

    def controllers(self) -> list[dict[str, Any]]:
        return [
            {
                "name": name,
                "description": info["description"],
                "gains_schema": info["schema"],
                "defaults": json_safe(info["defaults"]),
            }
            for name, info in sorted(gain_schemas().items())
        ]

    def controller(self) -> dict[str, Any]:
        """The live controller and gains, with its stability margins on this rig."""
        self.status.require_alive()
        status = self.status.get()
        ctrl = status["controller"]
        delay = float(status["backend"].get("transport_delay_s", 0.0) or 0.0)
        plant = self.rig.plant_model() or self.loop.model
        design = self.loop.model
        key = json.dumps(
            [ctrl, delay, plant.params.to_dict(), plant.n_modes, design.params.to_dict()],
            sort_keys=True,
        )
        out = {**ctrl, "margins": self._margins(key, ctrl, plant, delay)}
        if design.params != plant.params:
            # The live pair differs from the truth: also the same law designed on the truth.
            matched = FlexLinkModel(plant.params, design.n_modes)
            out["margins_matched"] = self._margins(key + "|matched", ctrl, plant, delay, matched)
        return json_safe(out)

    def _margins(
        self, key: str, ctrl: dict[str, Any], plant: Any, delay_s: float, design: Any = None
    ) -> Any:
        """``controlcore.margins`` of the controller designed on ``design`` (default: the live
        design model) on ``plant`` (cached: a scan takes ~0.15 s)."""
        if key not in self._margins_cache:
            try:
                controller = ControllerChoice(**ctrl).build(design or self.loop.model,
                                                           1.0 / self.rate_hz,
                                                           delay_s=delay_s)  # fmt: skip
                found = margins(plant, controller, self.rate_hz, delay_s).to_dict()
            except Exception as exc:  # noqa: BLE001 - margins inform; they never block a read
                found = {"error": f"{type(exc).__name__}: {exc}"}
            if len(self._margins_cache) > 64:
                self._margins_cache.clear()
            self._margins_cache[key] = found
        return self._margins_cache[key]

    def reference(self) -> dict[str, Any]:
        self.status.require_alive()
        return json_safe(self.status.get()["reference"])

    def model(self) -> dict[str, Any]:
        return json_safe(self.rig.view(self.loop.model))

    # --- commands ------------------------------------------------------------------------
    def _command(self, call: Any, *args: Any) -> Any:
        self.status.require_alive()
        self.status.changed()
        try:
            return call(*args)
        finally:
            self.status.changed()

    def set_controller(self, name: str, gains: dict[str, Any]) -> dict[str, Any]:
        result = self._command(self.loop.set_controller, name, gains)
        self.recorder.event("controller", seq=self.loop.ring.seq, **result)
        return json_safe(result)

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]:
        result = self._command(self.loop.set_gains, gains)
        self.recorder.event("gains", changed=gains, seq=self.loop.ring.seq, **result)
        return json_safe(result)

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        result = self._command(self.loop.set_reference, spec)
        self.recorder.event("reference", seq=self.loop.ring.seq, reference=result)
        return json_safe(result)

    def run(
        self, duration_s: float | None, operator: str | None = None, *, home: bool = False
    ) -> dict[str, Any]:
        """IDLE → RUNNING, recorded: the files are opened before the loop is asked.
        ``home``: first bring the arm to rest at θ = 0 (``home()``, blocking)."""
        self.status.require_alive()
        self.recording.preflight(duration_s)  # 422/507 before the arm is homed
        if home:
            self.home()
        with self.recording.lock:
            duration = self.recording.check_limits(duration_s)
            self.pump.drain()  # the previous run's last rows
            status = self.status.get(fresh=True)
            run_id = self.recording.begin(
                {
                    "duration_s": duration,
                    "requested_duration_s": duration_s,
                    "operator": operator,
                    "controller": status["controller"],
                    "reference": status["reference"],
                    "model": self.model(),
                    "backend": status["backend"],
                    "rate_hz": self.rate_hz,
                    "limits": status["limits"],
                    "software_version": SOFTWARE_VERSION,
                    "loop_runner": self.settings.loop_runner,
                }
            )
            try:
                info = self._command(self.loop.run, duration)
            except BaseException:
                self.recorder.discard()
                raise
            self.recorder.started(info["start_seq"], loop_run_id=info["id"])
        for listener in self.run_listeners:
            listener(run_id, operator)
        return {"mode": "RUNNING", "run_id": run_id, "loop_run": json_safe(info)}

    def stop(self) -> dict[str, Any]:
        info = self._command(self.loop.stop)
        return {"mode": self.mode(), "run_id": self._last_run_id(), "loop_run": json_safe(info)}

    def estop(self) -> dict[str, Any]:
        """Always answers: a dead loop applies no torque (the device's watchdog covers it)."""
        if not self.status.alive:
            status = self.status.get(fresh=True)
            return {"mode": status["mode"], "reason": status["reason"]}
        self.status.changed()
        self.loop.estop()
        status = self.status.get(fresh=True)
        return {"mode": status["mode"], "reason": status["reason"]}

    def reset(self, rig: bool = False) -> dict[str, Any]:
        """FAULT/ESTOP → IDLE; a dead loop is restarted (with the controller, gains and
        reference that were live: the loop handle re-applies them). ``rig``: the simulated
        rig is also rebuilt from its configuration, at rest at θ = 0 (409 on hardware)."""
        if rig and not self.rig.editable:
            raise LabError(409, "conflict", "only a simulated rig can be reset to rest", "rig")
        self.status.changed()
        with children_ignore_sigint():
            if rig and self.status.alive:
                with self.recording.lock:
                    if self.status.get(fresh=True)["mode"] == "RUNNING":
                        raise LabError(409, "conflict", "stop the run before resetting the rig")
                    # The server's own factory: the rig exactly as PUT /api/model built it.
                    self.loop.replace_backend(self.rig.factory())
            self.loop.reset()  # a dead loop respawns with a fresh rig anyway
        self.status.changed()
        try:  # the stream reopens now, not at the pump's next tick: a client may connect first
            self.pump.tick()
        except Exception:  # noqa: BLE001 - the pump's own tick tries again
            log.exception("the pump's tick after a reset failed")
        try:
            self._follow_ring()
        except Exception:  # noqa: BLE001 - the view is optional
            log.exception("the 3D view's process could not follow the new loop")
        status = self.status.get(fresh=True)
        return {"mode": status["mode"], "reason": status["reason"]}

    def home(self) -> dict[str, Any]:
        """Bring the arm to rest at θ = 0 (the loop's homing move); blocks until it ended.

        Refused (409) while running, from FAULT/ESTOP (reset first), and when the move ends
        anywhere but IDLE "homed" (the reason is in the message); 503 when the loop is down.
        """
        self.status.require_alive()
        if self.status.get(fresh=True)["mode"] == "RUNNING":
            raise LabError(409, "conflict", "stop the run before homing")
        result = self._command(self.loop.home)
        if result.get("mode") != "IDLE" or result.get("reason") != "homed":
            raise LabError(
                409,
                "conflict",
                f"homing ended in {result.get('mode')}: {result.get('reason')}",
                **json_safe({k: v for k, v in result.items() if k not in ("mode", "reason")}),
            )
        return json_safe(result)

    def _last_run_id(self) -> int | None:
        active = self.recorder.active_id
        return active if active is not None else self.recorder.last_id

    def set_model(self, changes: dict[str, Any]) -> dict[str, Any]:
        """Rebuild the simulated rig with ``changes`` (only while not running)."""
        with self.recording.lock:
            self.status.require_alive()
            if self.status.get(fresh=True)["mode"] == "RUNNING":
                raise LabError(409, "conflict", "stop the run before changing the model")
            config, factory = self.rig.updated(changes)
            self._command(self.loop.replace_backend, factory)
            self.rig.sim_config = config
            if self.scene is not None:
                try:
                    self.scene.set_model(self.loop.model)
                except Exception:  # noqa: BLE001 - the view is optional
                    log.exception("3D scene could not take the new model")
        return self.model()

    def simulate(self, request: dict[str, Any]) -> dict[str, Any]:
        """The same experiment in virtual time on a copy of the rig (never the live one)."""
        live = self.status.get()
        job = self.sim.job(
            request,
            fields=self.fields,
            rig=self.rig.sim_config or SimRigConfig(),
            controller=live["controller"],
            reference=live["reference"],
        )
        return self.sim.run(job)


def _start_scene(model: Any, settings: Settings) -> viz.BeamScene | None:
    """The viser scene, or None when it fails to start (the lab works without it)."""
    try:
        return viz.BeamScene(model, host=settings.viser_host, port=settings.viser_port)
    except Exception:  # noqa: BLE001 - the lab works without its 3D view
        log.exception("the 3D view failed to start; continuing without it")
        return None
