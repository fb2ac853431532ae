"""The 3D view in its own process, fed straight from the loop's shared-memory ring.

``BeamScene`` in the server's process costs the server's interpreter every viewer: viser
encodes and sends each frame once per client in its own thread and event loop, and all of it
waits for the same GIL as uvicorn's requests. ``SceneProcess`` runs the ``BeamScene`` in a
child process (spawned, its own GIL) that reads the newest row of the loop's ring
(``SampleRing`` with ``shared=True``) ``rate_hz`` times a second, so the server never hands it
a sample. The parent keeps a small handle with what the routes need (``port``, ``model``,
``snapshot()``, ``viewer_prefs()``, ``set_model()``), answered over a pipe.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from typing import Any

import numpy.typing as npt

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.ring import SampleRing

from .columns import SceneColumns
from .controls import ViewerPrefs
from .scene import SceneSnapshot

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
    from .scene import BeamScene

    params, n_modes = model_spec
    scene = BeamScene(
        FlexLinkModel(FlexLinkParams.from_dict(params), n_modes),
        host=host,
        port=port,
        max_fps=max_fps,
    )
    source = SampleRing.attach(ring.shm_name, ring.capacity, ring.width)
    conn.send(("ready", scene.port))
    period = 1.0 / rate_hz
    shown = -1
    next_frame = time.monotonic()
    try:
        while True:
            now = time.monotonic()
            if now >= next_frame:
                next_frame = max(next_frame + period, now)
                seq = source.seq
                if seq > 0 and seq != shown:  # a still loop (IDLE, no new rows) sends nothing
                    rows, _ = source.read_since(seq - 1, max_rows=1)
                    if rows.shape[0]:
                        scene.show_row(rows[-1], columns)
                        shown = seq
            if not conn.poll(max(0.0, next_frame - time.monotonic())):
                continue
            op, arg = conn.recv()
            if op == "close":
                conn.send(("ok", None))
                return
            if op == "snapshot":
                conn.send(("ok", scene.snapshot()))
            elif op == "prefs":
                conn.send(("ok", scene.viewer_prefs()))
            elif op == "set_model":
                params, n_modes = arg
                scene.set_model(FlexLinkModel(FlexLinkParams.from_dict(params), n_modes))
                conn.send(("ok", None))
            elif op == "ring":
                source.close()
                source = SampleRing.attach(arg.shm_name, arg.capacity, arg.width)
                shown = -1
                conn.send(("ok", None))
            else:
                conn.send(("error", f"unknown request {op!r}"))
    finally:
        source.close()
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
        self._model = model
        self._lock = threading.Lock()  # one request on the pipe at a time
        ctx = mp.get_context("spawn")  # never fork a server full of threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_scene_main,
            args=(child, _model_spec(model), ring, columns, host, port, max_fps, rate_hz),
            name="flexlab-scene",
            daemon=True,
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"the scene process did not start within {start_timeout_s} s")
        _, self._port = self._conn.recv()
        self._closed = False

    @property
    def port(self) -> int:
        """The port the child's viser listens on."""
        return self._port

    @property
    def model(self) -> FlexLinkModel:
        return self._model

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def _ask(self, op: str, arg: Any = None, timeout_s: float = 10.0) -> Any:
        with self._lock:
            if self._closed:
                raise RuntimeError("the scene process is closed")
            self._conn.send((op, arg))
            if not self._conn.poll(timeout_s):
                raise TimeoutError(f"the scene process did not answer {op!r} in {timeout_s} s")
            status, value = self._conn.recv()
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
        self._ask("set_model", _model_spec(model))
        self._model = model

    def feed_from(self, ring: RingRef) -> None:
        """Read another ring (the loop was rebuilt); the columns stay."""
        self._ask("ring", ring)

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
