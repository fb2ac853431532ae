"""Run a ``ControlLoop`` in its own process, so no other Python thread can hold it up.

Why a process: measured on this machine (bench/RESULTS.md, "Control loop"), ``time.sleep``
overshoots by ~0.1 ms typically and ~1 ms at p99, so a 1 kHz loop has to spin the last part
of each period; and a spinning thread inside the server would keep the GIL from uvicorn and
viser (and they from it) for up to the 5 ms switch interval. In a process of its own the loop
spins on its own core (``realtime.claim_cpu``), the server keeps the other.

``LoopProcess`` implements ``LoopHandle`` like ``ControlLoop``. Commands travel over a pipe and
are applied by the child's loop at a cycle boundary; samples come back through a
``SampleRing`` in shared memory, read without locks. A controller is designed here, in the
parent (gains validated, LQR/Kalman solved), and handed over pickled without its model (the
child substitutes its own), so the child's command thread only unpickles small arrays and the
cycle swaps a reference. If the child dies, ``status()`` says so (alive False, FAULT, the exit
signal), the parent appends a FAULT row to the ring for the stream, and ``reset()`` starts a
new child with the controller and reference that were live; on a physical rig the device's
own watchdog has zeroed the torque within 50 ms.
"""

from __future__ import annotations

import dataclasses
import io
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable
from multiprocessing import connection, shared_memory
from typing import Any

from . import realtime
from .backend import Backend
from .controllers.base import Controller
from .estop_latch import EstopLatch
from .estop_listener import STALL_AFTER_S as LISTENER_STALL_AFTER_S
from .estop_listener import EstopListener
from .homing import describe, wait_for_end
from .lifeline import Lifeline
from .loop import ControlLoop
from .loop_commands import (
    ControllerDesigns,
    LoopCommandError,
    build_reference,
    command_error,
    follows_the_controller,
)
from .loop_handle import LoopStatus
from .loop_stats import LoopStats
from .model import FlexLinkModel
from .params import FlexLinkParams
from .ring import SampleRing
from .safety import Mode
from .signals import SampleSchema

__all__ = ["LoopProcess"]

_CTX = mp.get_context("spawn")  # fork is unsafe beside uvicorn's and viser's threads
_READ_ONLY = frozenset({"status"})  # the calls that change nothing in the loop
_CHILD_METHODS = frozenset(
    {"install_controller", "install_reference", "run", "stop", "estop", "reset", "status", "home"}
)
_MODEL_TOKEN = "design-model"
_THREAD_ENDED = 1 << 16  # not an exit code: the loop thread ended, its process had not
#: No cycle started for this long [s] while the process lives: the loop is stalled (stopped,
#: starved). 100 periods: far beyond any scheduling hiccup, far below a human's reaction.
#: (One rule for the web tier's health and the listener's.)
STALL_AFTER_S = LISTENER_STALL_AFTER_S
_ESTOP_KILL_AFTER_S = 0.5  # [s] a press the loop has not applied by then is enforced by a kill
_WEB_TIER_GONE = "the server (web tier) is gone: the run was stopped with torque 0"


class _Pickler(pickle.Pickler):
    """Pickles a controller without its design model (the child has an equal one)."""

    def __init__(self, file: io.BytesIO, model: FlexLinkModel) -> None:
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._model = model

    def persistent_id(self, obj: Any) -> str | None:
        return _MODEL_TOKEN if obj is self._model else None


class _Unpickler(pickle.Unpickler):
    def __init__(self, data: bytes, model: FlexLinkModel) -> None:
        super().__init__(io.BytesIO(data))
        self._model = model

    def persistent_load(self, pid: Any) -> Any:
        if pid != _MODEL_TOKEN:
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        return self._model


def _dumps(obj: Any, model: FlexLinkModel) -> bytes:
    buf = io.BytesIO()
    _Pickler(buf, model).dump(obj)
    return buf.getvalue()


def _ready_info(loop: ControlLoop) -> dict[str, Any]:
    return {
        "shm_name": loop.ring.shm_name,
        "capacity": loop.ring.capacity,
        "n_gauges": loop.schema.n_gauges,
        "n_modal": loop.schema.n_modal,
        "params": loop.model.params.to_dict(),
        "n_modes": loop.model.n_modes,
        "stats_shm_name": loop.stats_shm_name,
        "rate_hz": loop.rate_hz,
        "delay_s": loop.delay_s,
        "controller": loop.status(timing=False).controller,
        "reference": loop.status(timing=False).reference,
    }


def _child_main(
    conn,
    backend_factory,
    loop_kwargs: dict[str, Any],
    cpu: int | None,
    estop_latch: EstopLatch,
    lifeline: Lifeline,
) -> None:
    """The loop process: build backend + loop, then serve commands until told to stop."""
    achieved = realtime.setup_loop_process(cpu)
    try:
        backend = backend_factory()
        loop = ControlLoop(
            backend, shared_ring=True, estop_flag=estop_latch, lifeline=lifeline, **loop_kwargs
        )
    except Exception as exc:  # noqa: BLE001 - reported to the parent
        conn.send(("fatal", f"{type(exc).__name__}: {exc}"))
        return
    realtime.freeze_heap()
    loop.start()  # returns once its thread holds the lifeline: "ready" includes it
    conn.send(("ready", {**_ready_info(loop), "realtime": achieved}))
    try:
        while True:
            try:
                data = conn.recv_bytes()
            except (EOFError, OSError):
                # The server that drove this loop is gone (killed, crashed): nobody records
                # the run or can reset it, so the rig is left safe at once, saying why.
                _leave_safe(loop)
                break
            req, method, args, kwargs = _Unpickler(data, loop.model).load()
            if method == "shutdown":
                conn.send((req, "ok", None))
                break
            try:
                conn.send((req, "ok", _serve(loop, method, args, kwargs)))
            except LoopCommandError as exc:
                conn.send((req, "cmd_error", (exc.code, exc.message, exc.field)))
            except Exception as exc:  # noqa: BLE001
                conn.send((req, "error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
    finally:
        loop.shutdown()
        loop.release_shared_memory()


def _leave_safe(loop: ControlLoop) -> None:
    """The parent is gone: FAULT (torque 0 from this cycle on), named in the log with what the
    loop's own record (its ring) then shows; the caller shuts the loop down."""
    was = loop.status(timing=False)
    seq = loop.ring.seq
    try:
        loop.fault(_WEB_TIER_GONE)
    except LoopCommandError:
        pass  # the thread is gone: shutdown deactivates the backend from here
    deadline = time.monotonic() + 0.1
    while loop.ring.seq <= seq + 1 and time.monotonic() < deadline:
        time.sleep(1e-3)  # bounded: the cycle after the fault's is at most a period away
    row = loop.ring.latest()
    ix = loop.schema.index
    now = "no cycle ran" if row is None else (
        f"mode {Mode(int(row[ix['mode']])).name}, torque {row[ix['torque']]:g} N m"
    )
    run = f", run {was.run.get('id')}" if was.mode == "RUNNING" else ""
    print(
        f"flexlab loop (pid {os.getpid()}): {_WEB_TIER_GONE} (was {was.mode}{run}; now {now}); "
        "backend deactivated, loop process exiting",
        file=sys.stderr,
        flush=True,
    )


def _serve(loop: ControlLoop, method: str, args: tuple, kwargs: dict[str, Any]) -> Any:
    """One command in the child's command thread."""
    if method == "commit_gains":
        name, gains, commit = args
        ctrl = loop.controller
        if ctrl.name != name or ctrl.gains.model_dump() != gains:
            raise LoopCommandError("conflict", "the controller changed meanwhile")
        # apply_to: a redesigned observer adopts the running state of the child's own.
        return loop.commit_gains(ctrl, lambda: commit.apply_to(ctrl))
    if method == "home":
        return loop.home(**kwargs, wait=False)  # the parent waits, on the shared ring
    if method == "replace_backend":
        result = loop.replace_backend(args[0])
        return {**result, **_ready_info(loop)}
    if method not in _CHILD_METHODS:
        raise LoopCommandError("not_found", f"no command {method!r}")
    return getattr(loop, method)(*args, **kwargs)


def _death_reason(exitcode: int | None) -> str:
    if exitcode is None:
        return "the control loop process is not running"
    if exitcode == _THREAD_ENDED:
        return "the control loop's thread ended (its process was killed)"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"the control loop process died ({name})"
    return f"the control loop process exited (code {exitcode})"


def _exit_status(pid: int) -> int | None:
    """How a process that is still being torn down ends, as ``Process.exitcode`` will say
    (-signal, or the exit code), read from /proc/<pid>/stat: its exit status (field 52, set
    as its main thread begins to exit) or, before that, a fatal signal still pending for
    that thread (field 31). ``_THREAD_ENDED`` if it is not exiting; None if unknown."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        status, pending = int(fields[52 - 3]), int(fields[31 - 3])
    except (OSError, IndexError, ValueError):
        return None
    if status & 0x7F:
        return -(status & 0x7F)
    if status:
        return status >> 8
    for sig in (signal.SIGKILL, signal.SIGTERM, signal.SIGSEGV, signal.SIGABRT, signal.SIGBUS):
        if pending >> (sig - 1) & 1:
            return -int(sig)
    return _THREAD_ENDED


class LoopProcess:
    """A ControlLoop in a child process; implements ``LoopHandle``.

    Parameters
    ----------
    backend_factory:
        A picklable callable returning a configured-or-not ``Backend`` (built in the child,
        e.g. ``functools.partial(hw.make_backend, "sim", clock="realtime")``).
    start_timeout_s:
        How long to wait for the child to report ready.
    estop_listen:
        ``(host, port)``: also start the rig core's HTTP E-STOP listener there (port 0: any
        free port; ``estop_listener.port`` says which). None: no listener.
    best_effort_stall_s:
        [s] the stall limit when no CPU could be claimed (best effort); None keeps the
        limits' own.
    isolate_cpu:
        Give the loop a CPU no other FlexLink loop holds (``realtime.claim_cpu``): the child
        pins itself there (and raises its priority where allowed), and the calling thread —
        and every thread it starts later, such as uvicorn's and viser's — is pinned to the
        other CPUs. ``status().realtime`` says which CPU, or why none.
    **loop_kwargs:
        Passed to ``ControlLoop`` (rate_hz, spin_s, ring_seconds, limits, controller, ...).
    """

    def __init__(
        self,
        backend_factory: Callable[[], Backend],
        *,
        start_timeout_s: float = 30.0,
        isolate_cpu: bool = False,
        estop_listen: tuple[str, int] | None = None,
        best_effort_stall_s: float | None = None,
        **loop_kwargs: Any,
    ) -> None:
        loop_kwargs.setdefault("spin_s", 1.0 / loop_kwargs.get("rate_hz", 1000.0))
        self._factory = backend_factory
        self._kwargs = loop_kwargs
        self._timeout = start_timeout_s
        self._lock = threading.Lock()
        self._proc: Any = None
        self._conn: Any = None
        self.ring: SampleRing | None = None
        self._stats: LoopStats | None = None
        self._status_cache: tuple[int, LoopStatus] | None = None
        self._last_status: LoopStatus | None = None
        # The controller and reference specs last applied: a new child starts with them.
        self._live: dict[str, Any] = {}
        self._mirror: Controller
        self._dead_reason = ""
        self._shm_names: tuple[str, ...] = ()
        self._unlinked = True
        self._request = 0
        # E-stop bypasses the pipe: the child's loop checks this latch at every cycle start.
        self.latch = EstopLatch(_CTX)
        self._estop_killed = False  # the death being noted was an e-stop's kill
        self._lifeline: Lifeline | None = None
        self._lost_at: float | None = None  # [s, monotonic] when the lifeline broke
        self._lost_exit: int | None = None  # how the child was ending at that moment
        self._stopping = False
        self._claim = realtime.claim_cpu() if isolate_cpu else realtime.CpuClaim(None, "off")
        if best_effort_stall_s is not None and self._claim.level == "best_effort":
            # No CPU of its own: the loop shares one, and the pinned loop's stall limit would
            # fault it on any busy moment. The caller says how long a stall may be then (the
            # lab: the simulated rig only, which runs in lockstep and invents no physics).
            limits = loop_kwargs.get("limits")
            own = loop_kwargs.get("max_stall_s") or (limits.max_stall_s if limits else 0.0)
            stall = max(best_effort_stall_s, float(own))
            loop_kwargs["max_stall_s"] = stall
            self._claim.note += f"; best effort: stall limit {stall * 1e3:g} ms"
        self._undo_pin: Callable[[], None] = lambda: None
        if self._claim.keep_off:  # before any child starts: each inherits it
            self._undo_pin = realtime.keep_caller_off(self._claim.keep_off)
        # The rig core's own E-STOP door (controlcore.estop_listener), started first so that
        # it imports while the loop process does.
        self.estop_listener: EstopListener | None = None
        if estop_listen is not None:
            self.estop_listener = EstopListener(
                _CTX,
                self.latch,
                *estop_listen,
                kill_after_s=_ESTOP_KILL_AFTER_S,
                avoid_cpu=self._claim.cpu,
            )
        try:
            self._spawn()
            if self.estop_listener is not None:
                self.estop_listener.wait_ready(self._timeout)
        except BaseException:
            self._stop_listener()
            if self._proc is not None:
                self._proc.kill()
            self._claim.release()
            self._undo_pin()
            raise

    def _stop_listener(self) -> None:
        if self.estop_listener is not None:
            self.estop_listener.close()

    # --- child management ----------------------------------------------------------------
    def _spawn(self) -> None:
        parent, child = _CTX.Pipe()
        lifeline = Lifeline(_CTX)  # a new one per child: a broken lifeline stays broken
        proc = _CTX.Process(
            target=_child_main,
            args=(child, self._factory, self._kwargs, self._claim.cpu, self.latch, lifeline),
            name="flexlab-loop",
            daemon=True,
        )
        self.latch.settle()  # presses so far were answered by the Reset that led here
        with realtime.child_environment():
            proc.start()
        child.close()
        if not parent.poll(self._timeout):
            proc.kill()
            raise RuntimeError("the control loop process did not start in time")
        kind, info = parent.recv()
        if kind != "ready":
            proc.join(1.0)
            raise RuntimeError(f"the control loop process failed to start: {info}")
        self._proc, self._conn = proc, parent
        self._lifeline, self._lost_at = lifeline, None
        self._claim.loop = info.get("realtime", self._claim.loop)
        old = self.ring
        self.schema = SampleSchema(info["n_gauges"], info["n_modal"])
        self.ring = SampleRing.attach(info["shm_name"], info["capacity"], self.schema.width)
        if old is not None:
            old.close()
        old_stats, self._stats = self._stats, LoopStats.attach(info["stats_shm_name"])
        if old_stats is not None:
            old_stats.close()
        self._status_cache = None
        self._dead_reason = ""
        self._estop_killed = False
        self.latch.serve(proc.pid)  # from now on the listener may kill it to enforce a press
        self._shm_names = (info["shm_name"], info["stats_shm_name"])
        self._unlinked = False
        self._adopt(info)

    def _adopt(self, info: dict[str, Any]) -> None:
        """Take the child's design model, rate and delay, and mirror its controller here."""
        self.rate_hz = float(info["rate_hz"])
        self.dt = 1.0 / self.rate_hz
        self.delay_s = float(info["delay_s"])
        self.model = FlexLinkModel(FlexLinkParams.from_dict(info["params"]), info["n_modes"])
        self._designs = ControllerDesigns(self.model, self.dt, self.delay_s)
        spec = info["controller"]
        self._mirror = self._design(spec["name"], spec["gains"])
        self._live = {"controller": spec, "reference": info["reference"]}

    def _design(self, name: str, gains: dict[str, Any]) -> Controller:
        return self._designs.build(name, gains)

    @property
    def layout(self) -> SampleSchema:
        """Old name of ``schema`` (kept until server/ and tests moved)."""
        return self.schema

    @property
    def alive(self) -> bool:
        return self._lost_at is None and self._proc is not None and self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        return self._proc.pid if self._proc is not None else None

    def wait_until_ended(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s``; True once the loop has ended.

        Waits on the child's lifeline (``controlcore.lifeline``), which breaks as the loop
        thread dies, microseconds after a SIGKILL; where that is not available, on the
        process's sentinel, which is ready only once the kernel has torn the child down.
        The loop then counts as down (``alive`` False) from this moment.
        """
        proc, lifeline = self._proc, self._lifeline
        if proc is None or self._lost_at is not None:
            time.sleep(timeout_s)
            return False
        if lifeline is not None and lifeline.usable:
            # (a child that died before its thread held the lifeline: the sentinel tells)
            ended = lifeline.wait(timeout_s) or not proc.is_alive()
        else:
            ended = bool(connection.wait([proc.sentinel], timeout_s))
        if not ended or self._stopping or proc is not self._proc:
            return False
        self._lost_at = time.monotonic()
        self._lost_exit = _exit_status(proc.pid) if proc.exitcode is None else proc.exitcode
        if self._lost_exit == _THREAD_ENDED:
            proc.kill()  # its loop thread is gone: nothing in it drives the rig any more
        return True

    def _note_death(self) -> str:
        """Once, when the child is found dead: name the death and publish a FAULT row (an
        ESTOP row when an E-STOP's kill was the death)."""
        if not self._dead_reason:
            self.latch.unserved(self.pid)
            self._estop_killed = self._estop_killed or self.latch.killed
            self._dead_reason = self._name_death()
            self._unlink_child_memory()
            ring = self.ring
            latest = ring.latest() if ring is not None else None
            if ring is not None and latest is not None:
                # The writer is gone, so this process may write the ring's last word.
                ix = self.schema.index
                latest[ix["t"]] += self.dt
                latest[ix["torque"]] = latest[ix["torque_requested"]] = 0.0
                latest[ix["mode"]] = int(Mode.ESTOP if self._estop_killed else Mode.FAULT)
                ring.append(latest)
        return self._dead_reason

    def _name_death(self) -> str:
        """The death's cause, and how long after the newest sample it was noticed."""
        proc = self._proc
        if self._lost_at is not None:  # noticed by the lifeline, maybe before the exit ended
            exitcode = self._lost_exit
        else:
            exitcode = proc.exitcode if proc is not None else None
        reason = _death_reason(exitcode)
        if self._estop_killed:
            reason = (
                f"emergency stop: the loop did not apply it within {_ESTOP_KILL_AFTER_S:g} s, "
                f"so its process was killed to enforce it ({reason})"
            )
        last = self._stats.latest_start() if self._stats is not None else None
        if self._lost_at is not None and last is not None:
            reason += f"; noticed {1e3 * (self._lost_at - last):.1f} ms after its last cycle"
        return reason

    def _unlink_child_memory(self) -> None:
        """Unlink the dead child's ring and statistics segments (it cannot any more).

        Only the names go: this process's mappings stay readable until the respawn closes
        them, so the stream still gets the FAULT row. Without this a killed child leaves two
        segments in /dev/shm and the resource tracker warns at exit.
        """
        if self._unlinked:
            return
        self._unlinked = True
        for name in self._shm_names:
            try:
                segment = shared_memory.SharedMemory(name=name)
            except FileNotFoundError:
                continue  # the child did unlink it (a clean exit)
            try:
                segment.unlink()  # also drops the resource tracker's entry
            except FileNotFoundError:
                pass
            finally:
                segment.close()

    def _call(self, method: str, *args: Any, timeout_s: float = 5.0, **kwargs: Any) -> Any:
        with self._lock:
            if not self.alive:
                raise LoopCommandError("conflict", self._note_death())
            self._request += 1
            req = self._request
            try:
                self._conn.send_bytes(_dumps((req, method, args, kwargs), self.model))
                while True:
                    if not self._conn.poll(timeout_s):
                        raise LoopCommandError(
                            "conflict", "the control loop process did not answer"
                        )
                    got, kind, payload = self._conn.recv()
                    if got == req:
                        break  # older replies (from calls that timed out) are dropped
            except (EOFError, OSError) as exc:
                self._proc.join(1.0)
                raise LoopCommandError("conflict", self._note_death()) from exc
            finally:
                if method not in _READ_ONLY:
                    # The command may be applied before the loop publishes the cycle's status
                    # version: the next status() must ask the child, whatever the version says.
                    self._status_cache = None
        if kind == "ok":
            return payload
        if kind == "cmd_error":
            code, message, field = payload
            raise LoopCommandError(code, message, field)
        raise RuntimeError(payload)

    # --- the LoopHandle commands ---------------------------------------------------------
    def set_controller(self, name: str, gains: dict[str, Any] | None = None) -> dict[str, Any]:
        ctrl = self._design(name, gains or {})  # the slow part, here and not in the child
        spec = self._live["reference"]
        reference = self._reference(spec, ctrl) if follows_the_controller(spec) else None
        result = self._call("install_controller", ctrl, reference)
        self._mirror = ctrl
        self._live["controller"] = result
        if reference is not None:
            self._live["reference"] = reference[1]
        return result

    def _reference(self, spec: dict[str, Any], ctrl: Controller) -> tuple[Any, dict[str, Any]]:
        return build_reference(self.model, self.rate_hz, spec, ctrl, self.delay_s)

    def set_gains(self, gains: dict[str, Any]) -> dict[str, Any]:
        if not isinstance(gains, dict):
            raise LoopCommandError("invalid", "gains must be an object", "gains")
        mirror = self._mirror  # never runs: its design equals the child's controller's
        try:
            commit = mirror.prepare_gains(**gains)  # validation and redesign, here
        except Exception as exc:
            raise command_error(exc, "gains") from exc
        was = (mirror.name, mirror.gains.model_dump())
        result = self._call("commit_gains", *was, commit)  # pickled: the updates only
        commit()  # the mirror follows the child
        self._live["controller"] = result
        return result

    def set_reference(self, spec: dict[str, Any]) -> dict[str, Any]:
        ref, clean = self._reference(spec, self._mirror)  # built here, shipped prebuilt
        result = self._call("install_reference", ref, clean)
        self._live["reference"] = result
        return result

    def run(self, duration_s: float | None = None) -> dict[str, Any]:
        return self._call("run", duration_s)

    def stop(self) -> dict[str, Any]:
        return self._call("stop")

    def estop(self, timeout_s: float = _ESTOP_KILL_AFTER_S) -> dict[str, Any]:
        """Always succeeds, without waiting behind other commands.

        Presses the shared E-STOP latch (``controlcore.estop_latch``), which the loop applies
        at its next cycle start, and waits for the loop to say it wrote the torque-0 row. If
        it does not within ``timeout_s`` the child is killed (the device's own watchdog then
        zeroes the output) and the death is recorded as this e-stop.
        """
        if not self.alive:
            return {"mode": "ESTOP", "loop": "not running"}
        press = self.latch.wait(self.latch.press(), timeout_s)
        if press.applied:
            return {"mode": "ESTOP"}
        self.latch.mark_killed()
        self.kill("")
        return {"mode": "ESTOP", "killed": True}

    def reset(self, rig: bool = False) -> dict[str, Any]:
        """FAULT/ESTOP → IDLE; a dead child is replaced by a new one that starts with the
        controller, gains and reference that were live (and a fresh rig from the factory).
        ``rig=True``: a simulated rig is also rebuilt at rest at θ = 0 (see ControlLoop)."""
        if self.alive:
            return self._call("reset", rig, timeout_s=30.0 if rig else 5.0)
        if self._proc is not None:
            self._proc.join(2.0)  # a child noticed dying early may still be exiting
        self._kwargs.update(self._live)
        self._spawn()
        return {"mode": "IDLE", "restarted": True, "rig_reset": rig}

    def home(
        self, *, torque_limit_nm: float = 1.0, timeout_s: float | None = None, wait: bool = True
    ) -> dict[str, Any]:
        """ControlLoop.home in the child; the waiting (``wait``) is done here, on the ring."""
        info = self._call("home", torque_limit_nm=torque_limit_nm, timeout_s=timeout_s)
        if not wait:
            return info
        homing = info["homing"]
        row = wait_for_end(
            self.ring, self.schema, homing["seq"], homing["timeout_s"], int(Mode.RUNNING)
        )
        if row is None:  # the plant's clock fell far behind the wall clock
            self.stop()
        # Ask the child itself (a loaded machine may take a while), not the cached status:
        # the reason tells "homed" from a stop or a fault.
        status = self._call("status", timing=False, timeout_s=10.0)
        self._status_cache = None
        return {
            "mode": status.mode,
            "reason": status.reason,
            "homing": homing,
            **describe(row, self.schema),
        }

    def replace_backend(self, factory: Callable[[], Backend]) -> dict[str, Any]:
        result = self._call("replace_backend", factory, timeout_s=30.0)
        self._factory = factory
        self._adopt(result)
        return {"backend": result["backend"]}

    def status(self) -> LoopStatus:
        stats = self._stats
        timing = stats.summary(self.rate_hz) if stats is not None else {}
        if not self.alive:
            return self._dead_status(timing)
        # Asking the child costs its loop thread the GIL for a while; ask only when the status
        # version (commands applied + transitions, published every cycle) says it changed.
        version = stats.version() if stats is not None else -1
        cached = self._status_cache
        stalled_s = self.cycle_age_s()
        if stalled_s > STALL_AFTER_S:
            # A stalled child cannot answer either: say so at once, never wait on the pipe.
            return dataclasses.replace(self.quick_status(), timing=timing)
        if cached is None or version < 0 or cached[0] != version:
            try:
                cached = (version, self._call("status", timing=False, timeout_s=1.0))
            except LoopCommandError as exc:
                if not self.alive:
                    return self._dead_status(timing)
                # Alive but not answering (stopped, starved): what was last known, saying so.
                last = self._last_status or LoopStatus(alive=True, mode="FAULT", reason="")
                return dataclasses.replace(
                    last, reason=exc.message, timing=timing, realtime=self._claim.to_dict()
                )
            self._status_cache = cached
        latest = self.ring.latest() if self.ring is not None else None
        status = dataclasses.replace(
            cached[1],
            stalled=False,
            cycle_age_s=stalled_s,
            timing=timing,  # percentiles computed here, from the shared statistics
            realtime_factor=stats.realtime_factor(self.dt) if stats is not None else 0.0,
            realtime=self._claim.to_dict(),
            t=float(latest[self.schema.index["t"]]) if latest is not None else cached[1].t,
        )
        self._last_status = status
        return status

    def status_version(self) -> tuple[bool, int]:
        """Changes whenever the status can have (a command applied, a transition, a death):
        shared memory only, so a cache of the status can check it for free."""
        stats = self._stats
        return self.alive, stats.version() if stats is not None else -1

    def cycle_age_s(self) -> float:
        """[s] since the newest cycle started (shared memory; 0 before the first)."""
        stats = self._stats
        last = stats.latest_start() if stats is not None else None
        return 0.0 if last is None else max(0.0, time.monotonic() - last)

    def quick_status(self) -> LoopStatus:
        """Without asking the child or taking any lock (for health): alive, the mode of the
        newest row, whether the loop is stalled; the rest as last known."""
        last = self._last_status or LoopStatus(alive=True, mode="IDLE", reason="")
        if not self.alive:
            reason = self._note_death()  # once; no lock, no wait
            mode = "ESTOP" if self._estop_killed else "FAULT"
            return dataclasses.replace(last, alive=False, mode=mode, reason=reason)
        age = self.cycle_age_s()
        ring = self.ring
        row = ring.latest() if ring is not None else None
        mode = last.mode if row is None else Mode(int(row[self.schema.index["mode"]])).name
        reason = last.reason if mode == last.mode else ""
        stalled = age > STALL_AFTER_S
        if stalled:  # the mode is as last published; the reason says why nothing moves
            reason = f"the control loop is stalled: no cycle for {age:.2f} s" + (
                f" (last: {reason})" if reason else ""
            )
        return dataclasses.replace(
            last,
            mode=mode,
            reason=reason,
            stalled=stalled,
            cycle_age_s=age,
            realtime=self._claim.to_dict(),
        )

    def estop_url(self, host: str | None = None) -> str | None:
        """Where to POST an E-STOP that bypasses the web tier (None: no listener)."""
        listener = self.estop_listener
        return listener.url(host) if listener is not None and listener.alive else None

    def _dead_status(self, timing: dict[str, float]) -> LoopStatus:
        """Same keys as a live status: FAULT, the death named, the rest as last seen."""
        reason = self._note_death()
        mode = "ESTOP" if self._estop_killed else "FAULT"
        last = self._last_status or LoopStatus(alive=False, mode=mode, reason=reason)
        return dataclasses.replace(
            last,
            alive=False,
            mode=mode,
            reason=reason,
            timing=timing,
            realtime_factor=0.0,
            realtime=self._claim.to_dict(),
        )

    def kill(self, reason: str) -> None:
        """SIGKILL the child; ``reason`` (if given) names the death instead of the signal."""
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._note_death()
        if reason:
            self._dead_reason = reason

    def shutdown(self) -> None:
        """Stop the child (it writes the safe command and closes the backend)."""
        if self._proc is None:
            self._stop_listener()
            return
        self._stopping = True  # its loop thread's end is not a death
        try:
            if self._proc.is_alive():
                self._call("shutdown", timeout_s=5.0)
        except Exception:  # noqa: BLE001 - fall through to kill
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        if self._proc.exitcode != 0:
            self._unlink_child_memory()  # it did not get to release them itself
        self._proc = None
        if self.ring is not None:
            self.ring.close()
        if self._stats is not None:
            self._stats.close()
            self._stats = None
        self.latch.unserved()
        self._stop_listener()
        self._claim.release()
        self._undo_pin()

    def __enter__(self) -> LoopProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
