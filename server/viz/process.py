"""The 3D view in its own process, fed straight from the loop's shared-memory ring.

``BeamScene`` in the server's process costs the server's interpreter every viewer: viser
encodes and sends each frame once per client in its own thread and event loop, and all of it
waits for the same GIL as uvicorn's requests. ``SceneProcess`` runs the ``BeamScene`` in a
child process (spawned, its own GIL) that reads the newest row of the loop's ring
(``SampleRing`` with ``shared=True``) ``rate_hz`` times a second, so the server never hands it
a sample. The parent keeps a small handle with what the routes need (``port``, ``model``,
``snapshot()``, ``viewer_prefs()``, ``set_model()``, and replay's ``show_shared()``,
``show_view()``, ``view_tags()``, ``view_snapshot()``), answered over a pipe (``Op``).

Viewers reach the child's viser through the server's relay (``/viser``), which names the page's
view tag in a header on its upstream websocket, so per-viewer replay works the same here. Live
rows keep coming from the ring for every viewer that is not replaying (``BeamScene.show_row``).
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any, Literal

import numpy.typing as npt

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.ring import SampleRing

from .columns import SceneColumns, SceneInput
from .controls import ViewerPrefs
from .scene import LIVE, BeamScene, SceneSnapshot

__all__ = ["RingRef", "SceneProcess"]


@dataclass(frozen=True)
class RingRef:
    """How another process opens a shared ring: its shared-memory name and shape."""

    shm_name: str
    capacity: int
    width: int

    @classmethod
    def of(cls, ring: SampleRing) -> RingRef:
        if ring.shm_name is None:
            raise ValueError("the ring is not in shared memory (make it with shared=True)")
        return cls(ring.shm_name, ring.capacity, ring.width)


def _model_spec(model: FlexLinkModel) -> tuple[dict[str, Any], int]:
    return model.params.to_dict(), model.n_modes


#: What the parent may ask the child; each request is ``(op, arg)`` and each answer
#: ``("ok", value)`` or ``("error", message)``. ``arg`` per op: ``set_model`` a model spec,
#: ``ring`` a ``RingRef``, ``show_shared`` a ``SceneInput`` or None, ``show_view``
#: ``(tag, SceneInput | LIVE | None)``, ``view_snapshot`` a tag; the others None.
Op = Literal[
    "close",
    "model",
    "snapshot",
    "prefs",
    "set_model",
    "ring",
    "show_shared",
    "show_view",
    "view_tags",
    "view_snapshot",
]
ViewSample = SceneInput | str | None  # a recorded row, LIVE, or None (the shared scene)


class _Child:
    """The child's side: a BeamScene drawing the ring's newest row, answering requests."""

    def __init__(self, scene: BeamScene, ring: RingRef, columns: SceneColumns) -> None:
        self.scene = scene
        self.columns = columns
        self.source = SampleRing.attach(ring.shm_name, ring.capacity, ring.width)
        self.shown = -1

    def draw_newest(self) -> None:
        seq = self.source.seq
        if seq > 0 and seq != self.shown:  # a still loop (IDLE, no new rows) sends nothing
            rows, _ = self.source.read_since(seq - 1, max_rows=1)
            if rows.shape[0]:
                self.scene.show_row(rows[-1], self.columns)
                self.shown = seq

    def answer(self, op: Op, arg: Any) -> Any:
        scene = self.scene
        if op == "model":
            return _model_spec(scene.model)
        if op == "snapshot":
            return scene.snapshot()
        if op == "prefs":
            return scene.viewer_prefs()
        if op == "set_model":
            params, n_modes = arg
            scene.set_model(FlexLinkModel(FlexLinkParams.from_dict(params), n_modes))
            return None
        if op == "ring":
            self.source.close()
            self.source = SampleRing.attach(arg.shm_name, arg.capacity, arg.width)
            self.shown = -1
            return None
        if op == "show_shared":
            scene.show_shared(arg)
            return None
        if op == "show_view":
            tag, sample = arg
            return scene.show_view(tag, sample)
        if op == "view_tags":
            return scene.view_tags()
        if op == "view_snapshot":
            return scene.view_snapshot(arg)
        raise ValueError(f"unknown request {op!r}")


def _scene_main(
    conn: Connection,
    model_spec: tuple[dict[str, Any], int],
    ring: RingRef,
    columns: SceneColumns,
    host: str,
    port: int,
    max_fps: float,
    rate_hz: float,
) -> None:
    """The child: a BeamScene fed from the ring; answers the parent's requests between frames."""
    params, n_modes = model_spec
    scene = BeamScene(
        FlexLinkModel(FlexLinkParams.from_dict(params), n_modes),
        host=host,
        port=port,
        max_fps=max_fps,
    )
    child = _Child(scene, ring, columns)
    conn.send(("ready", scene.port))
    period = 1.0 / rate_hz
    next_frame = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if now >= next_frame:
                next_frame = max(next_frame + period, now)
                child.draw_newest()
            if not conn.poll(max(0.0, next_frame - time.monotonic())):
                continue
            op, arg = conn.recv()
            if op == "close":
                conn.send(("ok", None))
                return
            try:
                conn.send(("ok", child.answer(op, arg)))
            except Exception as exc:  # noqa: BLE001 - tell the parent; keep drawing
                conn.send(("error", f"{type(exc).__name__}: {exc}"))
    except (EOFError, OSError):  # the parent is gone
        return
    finally:
        child.source.close()
        scene.close()


class SceneProcess:
    """A ``BeamScene`` in a child process reading ``ring``; see the module docstring.

    ``columns``: ``SceneColumns.from_schema(schema)`` of the rows in ``ring``. ``rate_hz``:
    how often the child looks for a new row (the scene draws at most ``max_fps``).
    """

    def __init__(
        self,
        model: FlexLinkModel,
        ring: RingRef,
        columns: SceneColumns,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        max_fps: float = 60.0,
        rate_hz: float = 30.0,
        start_timeout_s: float = 60.0,
    ) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self._lock = threading.Lock()  # one request on the pipe at a time
        # What a new child is started with: kept up to date by set_model and feed_from.
        self._model_spec = _model_spec(model)
        self._ring = ring
        self._fixed = (columns, host, port, max_fps, rate_hz)
        self._timeout_s = start_timeout_s
        self.restarts = 0
        self._closed = False
        self._spawn()

    def _spawn(self) -> None:
        ctx = mp.get_context("spawn")  # never fork a server full of threads
        conn, child = ctx.Pipe()
        columns, host, port, max_fps, rate_hz = self._fixed
        proc = ctx.Process(
            target=_scene_main,
            args=(child, self._model_spec, self._ring, columns, host, port, max_fps, rate_hz),
            name="flexlab-scene",
            daemon=True,
        )
        proc.start()
        child.close()
        if not conn.poll(self._timeout_s):
            proc.kill()
            raise RuntimeError(f"the scene process did not start within {self._timeout_s} s")
        try:
            _, self._port = conn.recv()
        except EOFError:  # it died starting (its traceback went to stderr)
            proc.join(timeout=5.0)
            conn.close()
            raise RuntimeError(
                f"the scene process exited while starting (code {proc.exitcode})"
            ) from None
        self._proc, self._conn = proc, conn

    def revive(self) -> bool:
        """Start a new child if this one died (with the model and ring last given); True if
        one was started. Viewers' viser clients reconnect through the relay by themselves;
        a replay shown in the old child is not carried over (that viewer shows live until its
        page next moves the replay)."""
        with self._lock:
            if self._closed or self._proc.is_alive():
                return False
            self._proc.join(timeout=1.0)
            self._conn.close()
            self._spawn()
            self.restarts += 1
            return True

    @property
    def port(self) -> int:
        """The port the child's viser listens on."""
        return self._port

    @property
    def model(self) -> FlexLinkModel:
        """The model the child draws (asked, so ``/api/viz/model`` shows what it uses)."""
        params, n_modes = self._ask("model")
        return FlexLinkModel(FlexLinkParams.from_dict(params), n_modes)

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    @property
    def pid(self) -> int | None:
        """The child's process id (the process drawing the scene)."""
        return self._proc.pid

    @property
    def exitcode(self) -> int | None:
        """How the current child ended (-signal or its code); None while it runs."""
        return self._proc.exitcode

    def _ask(self, op: Op, arg: Any = None, timeout_s: float = 10.0) -> Any:
        with self._lock:
            if self._closed:
                raise RuntimeError("the scene process is closed")
            try:
                self._conn.send((op, arg))
                if not self._conn.poll(timeout_s):
                    raise TimeoutError(f"the scene process did not answer {op!r} in {timeout_s} s")
                status, value = self._conn.recv()
            except (EOFError, OSError) as exc:
                raise RuntimeError(f"the scene process is gone ({exc!r})") from exc
        if status != "ok":
            raise RuntimeError(value)
        return value

    def snapshot(self) -> SceneSnapshot:
        """The child scene's state as last drawn."""
        return self._ask("snapshot")

    def viewer_prefs(self) -> dict[int, ViewerPrefs]:
        return self._ask("prefs")

    def set_model(self, model: FlexLinkModel) -> None:
        """Draw another model's mode shapes, section and gauges."""
        self._model_spec = _model_spec(model)
        self._ask("set_model", self._model_spec)

    def feed_from(self, ring: RingRef) -> None:
        """Read another ring (the loop was rebuilt); the columns stay."""
        self._ring = ring
        self._ask("ring", ring)

    # --- replay (server.replay drives these; see BeamScene) -----------------------------
    def show_shared(self, sample: Mapping[str, float] | SceneInput | None) -> None:
        """Every viewer (but those showing their own sample) sees ``sample``; None: live."""
        self._ask("show_shared", None if sample is None else _as_input(sample))

    def show_view(self, tag: str, sample: Mapping[str, float] | SceneInput | str | None) -> bool:
        """The viewer(s) tagged ``tag`` see ``sample``, ``LIVE`` or (None) the shared scene;
        False when no connected viewer has that tag."""
        own: ViewSample
        if isinstance(sample, str) and sample != LIVE:
            raise ValueError(f"a view shows a sample, {LIVE!r} or None, not {sample!r}")
        if sample is None or sample == LIVE:
            own = sample
        else:
            own = _as_input(sample)
        return bool(self._ask("show_view", (tag, own)))

    def view_tags(self) -> set[str]:
        """The view tags of the child's connected viewers."""
        return self._ask("view_tags")

    def view_snapshot(self, tag: str) -> dict[str, Any] | None:
        """What the viewer tagged ``tag`` sees (``BeamScene.view_snapshot``), or None."""
        return self._ask("view_snapshot", tag)

    def show_row(self, row: npt.ArrayLike, columns: SceneColumns) -> None:
        """Nothing to do: the child reads the ring itself (kept so callers written for
        ``BeamScene`` need no branch)."""

    def close(self) -> None:
        """Stop the child (and its viser). Safe to call twice."""
        if self._closed:
            return
        try:
            self._ask("close", timeout_s=5.0)
        except (OSError, EOFError, TimeoutError, RuntimeError):
            pass
        self._closed = True
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout=5.0)
        self._conn.close()

    def __enter__(self) -> SceneProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _as_input(sample: Mapping[str, float] | SceneInput) -> SceneInput:
    """A recorded row as the scene draws it (small and picklable for the pipe)."""
    return sample if isinstance(sample, SceneInput) else SceneInput.from_mapping(sample)
