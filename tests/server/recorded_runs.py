"""Recorded runs for the export/compare/plot tests, and a real uvicorn serving the exports router.

Runs are closed-loop simulations of the paper rig (``controlcore.simulate``), laid out in the
sample schema's columns and written by the recorder class itself, so the files are exactly what
the server records (header with units, shortest-repr floats, meta.json with events and
transitions). The app is a small FastAPI app with the project's error handlers and the exports
router, served by a real uvicorn on a loopback port (the lab is just its recorder: these
endpoints read the data directory only).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import uvicorn
from fastapi import FastAPI

from controlcore import FlexLinkModel, FlexLinkParams, Step, make_controller, simulate
from controlcore.signals import SampleSchema
from server.errors import install_error_handlers
from server.recorder import RunRecorder

SCHEMA = SampleSchema()
RATE_HZ = 1000.0


@dataclass(frozen=True)
class RunSpec:
    kp: float
    kd: float
    amplitude: float = 0.3  # [rad]
    start: float = 0.1  # [s] the step's time from the run start
    duration: float = 1.5  # [s]
    gain_change_at: int | None = None  # row index of a recorded live gain change
    operator: str = "alice"


def simulated_rows(spec: RunSpec, t_origin: float = 12.5) -> np.ndarray:
    """Rows of a joint-PD step run in the schema's column order; the last row is the first
    cycle after the run (mode IDLE), as the recorder writes it."""
    model = FlexLinkModel(FlexLinkParams.paper(), 3)
    dt = 1.0 / RATE_HZ
    ctrl = make_controller("joint_pd", model=model, dt=dt, kp=spec.kp, kd=spec.kd)
    res = simulate(model, ctrl, Step(spec.amplitude, start=spec.start), spec.duration, dt)
    n = res.t.shape[0]
    rng = np.random.default_rng(int(spec.kp * 100))
    cols = {
        "t": t_origin + res.t,
        "hub_angle": res.measured_angle,
        "hub_rate": res.hub_rate,
        "tip_deflection": res.tip_deflection_estimate,
        "tip_angle": res.tip_angle,
        "root_moment": res.root_moment,
        "torque": res.torque,
        "torque_requested": res.torque,
        "reference": res.reference,
        "reference_rate": res.reference_rate,
        "mode": np.ones(n),
        "exec_time": rng.uniform(5e-5, 2e-4, n),
        "period_error": rng.uniform(0, 1e-4, n),
    }
    for j in range(SCHEMA.n_gauges):
        cols[f"strain_{j}"] = res.strains[:, j]
    for i in range(SCHEMA.n_modal):
        cols[f"q_{i}"] = res.modal_estimate[:, i]
    rows = np.column_stack([cols[name] for name in SCHEMA.names])
    rows[-1, SCHEMA.index["mode"]] = 0.0  # the cycle after the run: IDLE
    return rows


def record_run(recorder: RunRecorder, spec: RunSpec) -> int:
    """Write one run through the recorder's own API; returns its id."""
    rows = simulated_rows(spec)
    start_seq = 1000
    meta: dict[str, Any] = {
        "duration_s": spec.duration,
        "operator": spec.operator,
        "controller": {"name": "joint_pd", "gains": {"kp": spec.kp, "kd": spec.kd}},
        "reference": {
            "kind": "step",
            "amplitude": spec.amplitude,
            "offset": 0.0,
            "start": spec.start,
            "shaper": "none",
        },  # fmt: skip
        "model": {
            "backend": "sim",
            "params": {"name": "paper rig", "payload_mass": 0.0, "beam_length": 1.0},
            "n_modes": 3,
            "actuator": {"delay_s": 0.0},
            "gauge_noise_v": 0.0,
        },  # fmt: skip
        "backend": {"name": "sim", "realtime": False},
        "rate_hz": RATE_HZ,
        "software_version": "test",
    }
    if hasattr(recorder, "open"):  # the recorder opens the files before the loop starts
        run_id = recorder.open(meta)
        recorder.started(start_seq)
    else:
        run_id = recorder.start({**meta, "start_seq": start_seq})
    half = rows.shape[0] // 2
    recorder.append(rows[:half], start_seq)
    if spec.gain_change_at is not None:
        recorder.event(
            "gains", changed={"kp": spec.kp * 2}, seq=start_seq + spec.gain_change_at,
            name="joint_pd", gains={"kp": spec.kp * 2, "kd": spec.kd},
        )  # fmt: skip
    recorder.append(rows[half:], start_seq + half)
    t = rows[:, SCHEMA.index["t"]]
    final = {
        "end_seq": start_seq + rows.shape[0] - 1,
        "end_reason": "run complete",
        "transitions": [
            {"t": float(t[0]), "from": "IDLE", "to": "RUNNING", "reason": "run"},
            {"t": float(t[-1]), "from": "RUNNING", "to": "IDLE", "reason": "run complete"},
        ],
        "loop_timing": {"rate_hz": RATE_HZ, "cycles": rows.shape[0], "overruns": 0},
    }
    recorder.finish(final, wait=True)
    return run_id


def make_recorder(data_dir: Path) -> RunRecorder:
    try:
        return RunRecorder(data_dir, [(c.name, c.unit) for c in SCHEMA.columns],
                           schema=SCHEMA.to_json(), rate_hz=RATE_HZ)  # fmt: skip
    except TypeError:  # the recorder that took plain field names
        return RunRecorder(data_dir, list(SCHEMA.names))


def make_app(recorder: RunRecorder) -> FastAPI:
    from server.api.exports import router

    app = FastAPI()
    install_error_handlers(app)
    app.include_router(router)
    app.state.lab = SimpleNamespace(recorder=recorder)
    return app


@contextmanager
def serve(app: FastAPI) -> Iterator[str]:
    """Serve ``app`` with a real uvicorn on a loopback port; yields its base URL."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    config = uvicorn.Config(app, log_level="warning", lifespan="off")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:  # uvicorn sets it once it listens
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.01)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)
        sock.close()


def write_runs(data_dir: Path, specs: Sequence[RunSpec]) -> Path:
    """Record ``specs`` as runs 1, 2, ... under ``data_dir``."""
    recorder = make_recorder(data_dir)
    for spec in specs:
        record_run(recorder, spec)
    return data_dir


@contextmanager
def client_for(data_dir: Path) -> Iterator[httpx.Client]:
    """An HTTP client of a real uvicorn serving the exports router over ``data_dir``."""
    with serve(make_app(make_recorder(data_dir))) as url:
        with httpx.Client(base_url=url, timeout=60.0) as client:
            yield client
