"""``LabClient``: drive a FlexLink Lab server from a script, a test or a notebook.

    from server.client import LabClient

    with LabClient("http://127.0.0.1:8000") as lab:
        lab.acquire_lease("group 3")                       # heartbeats in the background
        lab.set_controller("strain_feedback", kp=3.0, kv=1.2, g=1.0)
        run = lab.run_step(1.57, duration_s=3.0)           # recorded arrays, by column
        print(run.metrics["step_hub_angle"]["settling_time"])
        for frame in lab.stream(decimate=10, max_frames=50):
            print(frame.first_sample, frame.column("hub_angle")[-1])

Every endpoint has a typed method returning a light response model (``server.client_models``)
or named columns. The client needs only httpx (and pydantic): signals are numpy arrays when
numpy is importable, lists of floats otherwise (``HAS_NUMPY``). Errors raise
:class:`LabClientError` carrying the status, the error ``code`` and the
offending ``field``.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import httpx

from .client_models import (
    ControllerInfo,
    ControllerOut,
    HealthOut,
    LeaseInfo,
    LeaseOut,
    ModelOut,
    ModeOut,
    RunMeta,
    RunOut,
    SimulateOut,
    StateOut,
)

try:  # arrays when numpy is there; plain lists of floats otherwise
    import numpy as _np
except ImportError:
    _np = None

__all__ = ["LabClient", "LabClientError", "RunData", "StreamFrame", "HAS_NUMPY"]

#: Whether signals come back as numpy arrays (else lists: the client needs only httpx).
HAS_NUMPY = _np is not None


def _table(rows: list[list[float | None]], width: int) -> Any:
    """Rows as an (n, width) float array (None → NaN), or the list itself without numpy."""
    clean = [[math.nan if v is None else float(v) for v in r] for r in rows]
    if _np is None:
        return clean
    return _np.array(clean, dtype=float).reshape(len(clean), width)


def _column(samples: Any, k: int) -> Any:
    if _np is not None and isinstance(samples, _np.ndarray):
        return samples[:, k]
    return [row[k] for row in samples]


def _name(header_cell: str) -> str:
    """``"hub_angle [rad]"`` → ``"hub_angle"`` (the CSV header carries units)."""
    return header_cell.split(" [", 1)[0].strip()


class LabClientError(RuntimeError):
    """The server refused a call: HTTP ``status``, error ``code``, offending ``field``."""

    def __init__(self, status: int, body: dict[str, Any] | str) -> None:
        self.status = status
        self.body = body if isinstance(body, dict) else {"message": body}
        self.code: str = self.body.get("code", "")
        self.field: str | None = self.body.get("field")
        self.holder: str | None = self.body.get("holder")
        super().__init__(f"{status} {self.code}: {self.body.get('message', body)}")


@dataclass
class RunData:
    """A recorded run: its metadata and one column per field (SI units, ``units``).

    ``samples`` is an (n, len(fields)) numpy array, or a list of rows without numpy.
    """

    meta: dict[str, Any]
    fields: list[str]
    samples: Any
    units: list[str] = field(default_factory=list)

    def __getitem__(self, name: str) -> Any:
        return _column(self.samples, self.fields.index(name))

    @property
    def t(self) -> Any:
        return self["t"]

    @property
    def metrics(self) -> dict[str, Any]:
        return self.meta.get("metrics") or {}


@dataclass
class StreamFrame:
    """One websocket frame: ``samples`` rows of ``fields`` starting at loop seq ``first_sample``."""

    seq: int
    first_sample: int
    decimate: int
    fields: list[str]
    samples: Any  # (n, len(fields)) array, or a list of rows without numpy
    received_at: float = field(default=0.0)  # [s] time.monotonic() on arrival

    def column(self, name: str) -> Any:
        return _column(self.samples, self.fields.index(name))

    @property
    def sample_seqs(self) -> Any:
        """Loop sequence numbers of the rows."""
        n = len(self.samples)
        if _np is None:
            return [self.first_sample + self.decimate * k for k in range(n)]
        return self.first_sample + self.decimate * _np.arange(n)

    @classmethod
    def parse(cls, text: str | bytes, received_at: float | None = None) -> StreamFrame:
        d = json.loads(text)
        return cls(
            d["seq"],
            d["first_sample"],
            d.get("decimate", 1),
            d["fields"],
            _table(d["samples"], len(d["fields"])),
            time.monotonic() if received_at is None else received_at,
        )


class LabClient:
    """A typed client for the REST API and the stream of one server."""

    def __init__(self, url: str, *, timeout: float = 10.0, token: str | None = None) -> None:
        self.url = url.rstrip("/")
        self._http = httpx.Client(base_url=self.url, timeout=timeout)
        self.token = token
        self._heartbeat: threading.Thread | None = None
        self._heartbeat_stop = threading.Event()
        self._estop_url: str | None = None  # the rig core's E-STOP listener, from health

    # --- plumbing ------------------------------------------------------------------------
    def _headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"} if self.token else {}

    def _call(self, method: str, path: str, *, json_body: Any = None, **kw: Any) -> Any:
        r = self._http.request(method, path, json=json_body, headers=self._headers(), **kw)
        if r.status_code >= 400:
            try:
                body = r.json()
            except ValueError:
                body = r.text
            raise LabClientError(r.status_code, body)
        if r.headers.get("content-type", "").startswith("application/json"):
            return r.json()
        return r.content

    def close(self) -> None:
        """Stop the heartbeat, give the lease back (if held) and close the connection."""
        self._stop_heartbeat()
        if self.token:
            try:
                self.release_lease()
            except (LabClientError, httpx.TransportError):
                pass
        self._http.close()

    def __enter__(self) -> LabClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- health and state ----------------------------------------------------------------
    def health(self) -> HealthOut:
        return HealthOut.model_validate(self._call("GET", "/api/health"))

    def state(self) -> StateOut:
        return StateOut.model_validate(self._call("GET", "/api/state"))

    def wait_for_mode(self, *modes: str, timeout: float = 10.0, poll: float = 0.02) -> StateOut:
        """Poll the state until its mode is one of ``modes``."""
        deadline = time.monotonic() + timeout
        while True:
            state = self.state()
            if state.mode in modes:
                return state
            if time.monotonic() > deadline:
                raise TimeoutError(f"mode stayed {state.mode} (wanted {modes})")
            time.sleep(poll)

    # --- lease ---------------------------------------------------------------------------
    def acquire_lease(self, name: str, *, keep_alive: bool = True) -> LeaseOut:
        """Take the operator lease; with ``keep_alive`` a thread renews it until ``close()``."""
        lease = LeaseOut.model_validate(self._call("POST", "/api/lease", json_body={"name": name}))
        self.token = lease.token
        if keep_alive:
            self._start_heartbeat(max(0.2, lease.ttl_s / 3.0))
        return lease

    def heartbeat(self) -> LeaseInfo:
        return LeaseInfo.model_validate(self._call("POST", "/api/lease/heartbeat"))

    def lease(self) -> LeaseInfo:
        return LeaseInfo.model_validate(self._call("GET", "/api/lease"))

    def release_lease(self) -> LeaseInfo:
        self._stop_heartbeat()
        info = LeaseInfo.model_validate(self._call("DELETE", "/api/lease"))
        self.token = None
        return info

    def revoke_lease(self, lecturer_token: str) -> LeaseInfo:
        """Revoke whoever holds the lease (needs the lecturer token)."""
        r = self._http.delete("/api/lease", headers={"Authorization": f"Bearer {lecturer_token}"})
        if r.status_code >= 400:
            raise LabClientError(r.status_code, r.json())
        return LeaseInfo.model_validate(r.json())

    def _start_heartbeat(self, every_s: float) -> None:
        self._stop_heartbeat()
        self._heartbeat_stop.clear()

        def beat() -> None:
            while not self._heartbeat_stop.wait(every_s):
                try:
                    self.heartbeat()
                except (LabClientError, httpx.TransportError):
                    return

        self._heartbeat = threading.Thread(target=beat, name="lab-heartbeat", daemon=True)
        self._heartbeat.start()

    def _stop_heartbeat(self) -> None:
        self._heartbeat_stop.set()
        if self._heartbeat is not None and self._heartbeat is not threading.current_thread():
            self._heartbeat.join(timeout=2.0)
        self._heartbeat = None

    # --- controllers and reference -------------------------------------------------------
    def controllers(self) -> list[ControllerInfo]:
        return [ControllerInfo.model_validate(c) for c in self._call("GET", "/api/controllers")]

    def controller(self) -> ControllerOut:
        return ControllerOut.model_validate(self._call("GET", "/api/controller"))

    def set_controller(self, name: str, **gains: Any) -> ControllerOut:
        body = {"name": name, "gains": gains}
        return ControllerOut.model_validate(self._call("PUT", "/api/controller", json_body=body))

    def set_gains(self, **gains: Any) -> ControllerOut:
        body = {"gains": gains}
        return ControllerOut.model_validate(
            self._call("PATCH", "/api/controller/gains", json_body=body)
        )

    def reference(self) -> dict[str, Any]:
        return self._call("GET", "/api/reference")

    def set_reference(self, kind: str, **params: Any) -> dict[str, Any]:
        return self._call("PUT", "/api/reference", json_body={"kind": kind, **params})

    # --- run control ---------------------------------------------------------------------
    def run(self, duration_s: float | None = None) -> RunOut:
        body = {"duration_s": duration_s} if duration_s is not None else None
        return RunOut.model_validate(self._call("POST", "/api/run", json_body=body))

    def stop(self) -> RunOut:
        return RunOut.model_validate(self._call("POST", "/api/stop"))

    def estop(self) -> ModeOut:
        """E-STOP by both paths: the rig core's own listener first (``health().estop.http``:
        it never waits on this web server), then ``POST /api/estop``. Raises only if both
        fail; when the API is slow or down the listener's answer stands."""
        direct: dict[str, Any] | None = None
        try:
            direct = self.estop_direct()
        except (LabClientError, httpx.HTTPError, ValueError):
            direct = None
        try:
            return ModeOut.model_validate(self._call("POST", "/api/estop"))
        except (LabClientError, httpx.HTTPError):
            if direct is None:
                raise
            return ModeOut(mode="ESTOP", reason="emergency stop (rig core's listener)")

    def estop_direct(self, timeout: float = 2.0) -> dict[str, Any]:
        """Press the rig core's own E-STOP listener only; its answer (``applied``,
        ``applied_at_s`` [s, monotonic] of the loop's torque-0 row, or ``killed``).
        LabClientError 404 if the server has none (thread loop runner)."""
        if self._estop_url is None:
            url = (self.health().model_extra or {}).get("estop", {}).get("http")
            if not url:
                raise LabClientError(404, {"code": "not_found", "message": "no E-STOP listener"})
            self._estop_url = url
        r = httpx.post(self._estop_url, timeout=timeout)
        if r.status_code >= 400:
            raise LabClientError(r.status_code, r.text)
        return r.json()

    def reset(self, *, rig: bool = False) -> ModeOut:
        """Leave FAULT/ESTOP; ``rig=True`` also puts the simulated rig back at rest at θ = 0
        (409 on hardware, where :meth:`home` is the way back)."""
        body = {"rig": True} if rig else None
        return ModeOut.model_validate(self._call("POST", "/api/reset", json_body=body))

    def home(self) -> dict[str, Any]:
        """Bring the arm to rest at θ = 0 with the slow, torque-limited homing move; blocks
        until it ends and returns how (``mode`` IDLE and ``reason`` "homed" on success)."""
        return self._call("POST", "/api/home", timeout=120.0)

    # --- model ---------------------------------------------------------------------------
    def model(self) -> ModelOut:
        return ModelOut.model_validate(self._call("GET", "/api/model"))

    def set_model(self, **changes: Any) -> ModelOut:
        return ModelOut.model_validate(self._call("PUT", "/api/model", json_body=changes))

    # --- runs ----------------------------------------------------------------------------
    def runs(self) -> list[RunMeta]:
        return [RunMeta.model_validate(m) for m in self._call("GET", "/api/runs")]

    def run_info(self, run_id: int) -> RunMeta:
        return RunMeta.model_validate(self._call("GET", f"/api/runs/{run_id}"))

    def wait_for_run(self, run_id: int, *, timeout: float = 30.0) -> RunMeta:
        """Poll until the run's recording is closed (metrics written): its status is then how
        it ended (complete, stopped, faulted, estopped) or interrupted."""
        deadline = time.monotonic() + timeout
        while True:
            meta = self.run_info(run_id)
            if meta.status not in ("recording", "finishing"):
                return meta
            if time.monotonic() > deadline:
                raise TimeoutError(f"run {run_id} still {meta.status}")
            time.sleep(0.05)

    def run_data(self, run_id: int) -> RunData:
        """The run's metadata and samples (downloaded CSV parsed into arrays)."""
        meta = self.run_info(run_id).model_dump()
        text = self._call("GET", f"/api/runs/{run_id}/data.csv").decode()
        header, _, body = text.partition("\n")
        cells = header.strip().split(",")
        names = [_name(c) for c in cells]
        units = [c[len(n) :].strip(" []") for c, n in zip(cells, names, strict=True)]
        rows = [[float(v) for v in line.split(",")] for line in body.splitlines() if line]
        if rows and len(rows[-1]) != len(names):  # a half-written last line (still recording)
            rows = rows[:-1]
        return RunData(meta, names, _table(rows, len(names)), units)

    def run_step(
        self,
        amplitude: float,
        *,
        duration_s: float = 3.0,
        controller: str | None = None,
        gains: dict[str, Any] | None = None,
        timeout: float = 60.0,
        **reference: Any,
    ) -> RunData:
        """Step the hub by ``amplitude`` [rad] for ``duration_s`` [s]; returns the recording.

        Takes the lease as "LabClient" if none is held; sets the controller if given.
        """
        if not self.token:
            self.acquire_lease("LabClient")
        if controller is not None:
            self.set_controller(controller, **(gains or {}))
        elif gains:
            self.set_gains(**gains)
        self.set_reference("step", amplitude=amplitude, **reference)
        started = self.run(duration_s)
        if started.run_id is None:
            raise LabClientError(500, {"message": "the server did not record the run"})
        self.wait_for_mode("IDLE", "FAULT", "ESTOP", timeout=duration_s + timeout)
        self.wait_for_run(started.run_id, timeout=timeout)
        return self.run_data(started.run_id)

    # --- simulate ------------------------------------------------------------------------
    def simulate(
        self,
        *,
        duration_s: float = 2.0,
        controller: dict[str, Any] | None = None,
        reference: dict[str, Any] | None = None,
        model: dict[str, Any] | None = None,
        decimate: int = 1,
        fields: Sequence[str] | None = None,
        timeout: float = 120.0,
    ) -> SimulateOut:
        """An experiment in virtual time on a copy of the rig (the live rig is untouched)."""
        body: dict[str, Any] = {"duration_s": duration_s, "decimate": decimate}
        for key, value in (
            ("controller", controller),
            ("reference", reference),
            ("model", model),
            ("fields", list(fields) if fields else None),
        ):
            if value is not None:
                body[key] = value
        return SimulateOut.model_validate(
            self._call("POST", "/api/simulate", json_body=body, timeout=timeout)
        )

    # --- gain maps -----------------------------------------------------------------------
    def gain_map(
        self,
        controller: str | dict[str, Any],
        x: tuple[str, float, float, int],
        y: tuple[str, float, float, int],
        *,
        reference: dict[str, Any] | None = None,
        duration_s: float = 3.0,
        log: bool | tuple[bool, bool] = False,
        delay_margin: bool = True,
        progress: Any = None,
        timeout: float = 600.0,
        poll: float = 0.2,
    ) -> dict[str, Any]:
        """A gain map (``POST /api/maps``, polled until done): the finished job's ``result``
        (``x``, ``y``, ``metrics`` [iy][ix], ``stable``, ``mode``, ``reason``) plus its
        ``id`` (for ``GET /api/maps/{id}.png|.csv|.npz``). ``controller``: a name or
        ``{"name", "gains"}``; ``x``/``y``: (gain, lo, hi, n); ``progress(fraction)``."""
        lx, ly = (log, log) if isinstance(log, bool) else log
        body: dict[str, Any] = {
            "controller": {"name": controller} if isinstance(controller, str) else controller,
            "duration_s": duration_s,
            "x": {"gain": x[0], "lo": x[1], "hi": x[2], "n": x[3], "log": lx},
            "y": {"gain": y[0], "lo": y[1], "hi": y[2], "n": y[3], "log": ly},
            "delay_margin": delay_margin,
        }
        if reference is not None:
            body["reference"] = reference
        job = self._call("POST", "/api/maps", json_body=body)
        deadline = time.monotonic() + timeout
        while True:
            job = self._call("GET", f"/api/maps/{job['id']}")
            if progress is not None:
                progress(job["progress"])
            if job["status"] == "done":
                return {"id": job["id"], **job["result"]}
            if job["status"] in ("failed", "cancelled"):
                raise LabClientError(500, job.get("error") or {"message": job["status"]})
            if time.monotonic() > deadline:
                self._call("DELETE", f"/api/maps/{job['id']}")
                raise TimeoutError(f"map {job['id']} not done within {timeout} s")
            time.sleep(poll)  # polling interval, bounded by the deadline

    # --- stream --------------------------------------------------------------------------
    def stream(
        self,
        *,
        decimate: int = 1,
        max_frames: int | None = None,
        timeout: float = 5.0,
    ) -> Iterator[StreamFrame]:
        """Frames of the live stream, as they arrive (stops after ``max_frames`` if given)."""
        from websockets.sync.client import connect

        ws_url = self.url.replace("http://", "ws://").replace("https://", "wss://")
        n = 0
        with connect(f"{ws_url}/api/stream?decimate={int(decimate)}", max_size=None) as ws:
            while max_frames is None or n < max_frames:
                text = ws.recv(timeout=timeout)
                yield StreamFrame.parse(text)
                n += 1
