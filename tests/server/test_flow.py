"""The whole path a lab session takes, against a real server: lease → controller → reference →
run → stream → stop → CSV, and the CSV holds exactly the samples the stream delivered."""

from __future__ import annotations

import json
import socket
import time

import httpx
import numpy as np
from server_harness import LiveServer, StreamRecorder, wait_run_closed
from websockets.sync.client import connect

from server.client import LabClient


def test_full_flow_csv_equals_stream(live: LiveServer, operator: httpx.Client) -> None:
    """A 1 s run of the rigid PD: every recorded row is the streamed row, bit for bit."""
    r = operator.put("/api/controller", json={"name": "joint_pd", "gains": {"kp": 1.5, "kd": 0.6}})
    assert r.status_code == 200, r.text
    assert r.json()["gains"] == {"kp": 1.5, "kd": 0.6}
    r = operator.put("/api/reference", json={"kind": "step", "amplitude": 0.3})
    assert r.status_code == 200, r.text
    with StreamRecorder(live.ws_url) as stream:
        r = operator.post("/api/run", json={"duration_s": 1.0})
        assert r.status_code == 200, r.text
        started = r.json()
        run_id = started["run_id"]
        assert started["mode"] == "RUNNING"
        meta = wait_run_closed(operator, run_id)
        stream.wait_for_seq(meta["end_seq"])
    # The shipped limits: a FAULT here is a failure (its reason in the message).
    assert meta["end_reason"] == "run complete", (meta["end_reason"], meta["faults"])
    assert meta["controller"]["name"] == "joint_pd"
    assert meta["reference"]["amplitude"] == 0.3
    for key in ("model", "backend", "software_version", "loop_timing", "metrics", "faults"):
        assert key in meta, key
    csv = operator.get(f"/api/runs/{run_id}/data.csv")
    assert csv.status_code == 200
    assert csv.headers["content-type"].startswith("text/csv")
    assert csv.headers["content-disposition"] == f'attachment; filename="{meta["csv_filename"]}"'
    header, data = _parse_csv(csv.text)
    schema = operator.get("/api/schema").json()
    # One header line, "name [unit]" from the schema: strain stated dimensionless ("[1]").
    assert header == [f"{c['name']} [{c['unit']}]" for c in schema["columns"]]
    assert "strain_0 [1]" in header and "hub_angle [rad]" in header
    names = [h.split(" [")[0] for h in header]
    assert names == stream.frames[0].fields
    header = names
    start, end = meta["start_seq"], meta["end_seq"]
    assert data.shape[0] == end - start + 1 == meta["n_samples"] == meta["rows_recorded"]
    assert meta["cycles_executed"] == data.shape[0] and meta["samples_lost"] == 0
    streamed = stream.samples_by_seq()
    expected = np.array([streamed[s] for s in range(start, end + 1)])
    # The recording's t starts at 0; t0_s is the loop time of its first row.
    t_col = header.index("t")
    assert meta["t0_s"] == expected[0, t_col] and data[0, t_col] == 0.0
    expected[:, t_col] -= meta["t0_s"]
    # Exact equality: both are the same float64s printed with repr / JSON's shortest form.
    np.testing.assert_array_equal(data, expected)
    # Skipped deadlines: t advances one period per executed cycle unless cycles were skipped.
    skipped = round(data[-1, t_col] * meta["rate_hz"]) + 1 - data.shape[0]
    assert meta["cycles_skipped"] == skipped
    mode = data[:, header.index("mode")]
    assert (mode[:-1] == 1).all() and mode[-1] != 1  # RUNNING rows, then the first one after
    assert mode[-1] == 0
    t = data[:, header.index("t")]
    # 1 s of loop time, from the loop's clock: the last RUNNING row is before it, the end
    # row is the cycle that saw it elapse (skipped deadlines may leave a gap before it).
    assert t[-2] - t[0] < 1.0 <= t[-1] - t[0] + 1e-9
    # The server builds the run's binary column file as it closes the run (after its final
    # status; polled): the same numbers as the CSV served above.
    sidecar = live.data_dir / f"run-{run_id:06d}" / "samples.columns.npy"
    deadline = time.monotonic() + 15
    while not sidecar.with_suffix(".json").is_file() and time.monotonic() < deadline:
        time.sleep(0.05)  # polling interval, bounded by the deadline
    np.testing.assert_array_equal(np.load(sidecar), data.T)


def test_run_stopped_by_operator(live: LiveServer, operator: httpx.Client) -> None:
    """A run without duration runs until POST /api/stop; its recording ends there."""
    operator.put("/api/controller", json={"name": "joint_pd"})
    operator.put(
        "/api/reference", json={"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.318}
    )
    r = operator.post("/api/run")
    assert r.status_code == 200, r.text  # (a FAULT while homing: its reason)
    run_id = r.json()["run_id"]
    time.sleep(0.5)  # let the run last a while (not a synchronisation)
    r = operator.post("/api/stop")
    assert r.status_code == 200
    meta = wait_run_closed(operator, run_id)
    assert r.json()["mode"] == "IDLE", (r.json(), meta["end_reason"], meta["faults"])
    assert meta["status"] == "stopped" and meta["end_reason"] == "stop", meta
    # 0.5 s of wall time: executed or skipped, the cycles cover it (a loaded machine
    # skips deadlines rather than run late)
    assert meta["rows_recorded"] + meta["cycles_skipped"] > 450, meta
    assert "tracking_hub_angle" in meta["metrics"]


def test_stream_rate_gaps_and_decimation(live: LiveServer) -> None:
    """≥ 30 frames/s; consecutive frames continue sample numbers; decimation keeps every N-th."""
    with StreamRecorder(live.ws_url) as full, StreamRecorder(live.ws_url, decimate=10) as dec:
        time.sleep(1.5)  # the measuring window
    frames = full.frames[1:]
    span = frames[-1].received_at - frames[0].received_at
    assert (len(frames) - 1) / span >= 30.0
    for a, b in zip(frames, frames[1:], strict=False):
        assert b.seq == a.seq + 1
        assert b.first_sample == a.first_sample + a.samples.shape[0]
    seqs = np.concatenate([f.sample_seqs for f in dec.frames])
    assert (seqs % 10 == 0).all() and (np.diff(seqs) == 10).all()
    assert dec.frames[0].fields[0] == "t"


def test_slow_client_loses_frames_not_the_others(live: LiveServer) -> None:
    """A client that stops reading only loses its own frames; a reading client loses none."""
    sock = socket.create_connection(("127.0.0.1", live.port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 65536)
    ws_slow = connect(live.ws_url, sock=sock, max_size=None, max_queue=1)
    try:
        with StreamRecorder(live.ws_url) as fast:
            time.sleep(4.0)  # the slow client reads nothing meanwhile
            slow_frames = []
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                try:
                    slow_frames.append(json.loads(ws_slow.recv(timeout=0.5)))
                except TimeoutError:
                    break
                if len(slow_frames) > 400:
                    break
    finally:
        ws_slow.close()
    gaps = [b["seq"] - a["seq"] for a, b in zip(slow_frames, slow_frames[1:], strict=False)]
    assert max(gaps) > 1, "the stalled client should have lost frames"
    fast_seqs = [f.seq for f in fast.frames]
    assert np.all(np.diff(fast_seqs) == 1), "the reading client must lose nothing"
    assert len(fast.frames) >= 30 * 3.5


def test_lab_client_run_step_and_stream(live: LiveServer) -> None:
    """LabClient.run_step returns the recorded arrays; the stream iterator yields frames."""
    with LabClient(live.url) as client:
        client.revoke_lease("lecturer-secret-token")
        client.acquire_lease("notebook")
        client.reset()
        run = client.run_step(0.3, duration_s=0.5, controller="joint_pd", gains={"kp": 2.0})
        assert run.meta["status"] == "complete", (run.meta["end_reason"], run.meta["faults"])
        assert run.meta["controller"]["gains"]["kp"] == 2.0
        assert run["hub_angle"].shape == run.t.shape
        assert run["reference"][-2] == 0.3
        frames = list(client.stream(decimate=5, max_frames=3))
        assert [f.decimate for f in frames] == [5, 5, 5]
        assert client.state().mode == "IDLE"


def _parse_csv(text: str) -> tuple[list[str], np.ndarray]:
    header, _, body = text.partition("\n")
    rows = [[float(v) for v in line.split(",")] for line in body.splitlines() if line]
    return header.split(","), np.array(rows)
