"""Exports of recorded runs over a real uvicorn: MCAP, MAT and CSV read back equal the CSV the
recorder wrote, with the full metadata inside; the zip; envelopes; bad ids and columns."""

from __future__ import annotations

import io
import json
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from recorded_runs import (
    SCHEMA,
    RunSpec,
    client_for,
    make_recorder,
    record_run,
    simulated_rows,
    write_runs,
)
from server_harness import LiveServer, wait_run_closed

from server.envelopes import ensure_sidecar, envelope
from server.exports import EVENTS_TOPIC, SAMPLES_TOPIC, iter_csv, iter_mcap, write_export
from server.run_data import open_run

GAIN_ROW = 600  # row index of the recorded live gain change


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    specs = [
        RunSpec(kp=1.5, kd=0.6, gain_change_at=GAIN_ROW),
        RunSpec(kp=3.0, kd=0.8, operator="bob"),
    ]
    return write_runs(tmp_path_factory.mktemp("runs"), specs)


@pytest.fixture(scope="module")
def app_client(data_dir: Path) -> Iterator[httpx.Client]:
    with client_for(data_dir) as client:
        yield client


def csv_of(data_dir: Path, run_id: int) -> tuple[list[str], np.ndarray]:
    """The recorder's CSV read independently: header cells and the rows."""
    path = data_dir / f"run-{run_id:06d}" / "samples.csv"
    header = path.read_text().splitlines()[0].split(",")
    return header, np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)


def meta_of(data_dir: Path, run_id: int) -> dict:
    return json.loads((data_dir / f"run-{run_id:06d}" / "meta.json").read_text())


def assert_viewer_readable(schema: dict, where: str) -> None:
    """The rule Foxglove/Lichtblick apply when they turn a JSON Schema into message fields:
    an object with ``properties``; each field one plain type (boolean, string, number,
    integer, a nested object, or an array of those). A list of types is refused there."""
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), where
    for name, field in schema["properties"].items():
        kind = field.get("type")
        assert isinstance(kind, str), f"{where}.{name}: type {kind!r} is not one type name"
        if kind == "object":
            assert_viewer_readable(field, f"{where}.{name}")
        elif kind == "array":
            assert field["items"].get("type") in ("boolean", "string", "number", "integer")
        else:
            assert kind in ("boolean", "string", "number", "integer"), f"{where}.{name}: {kind}"


def read_mcap(data: bytes) -> dict:
    from mcap.reader import make_reader

    reader = make_reader(io.BytesIO(data))
    out: dict = {"samples": [], "events": [], "schemas": {}, "channels": {}}
    for schema, channel, message in reader.iter_messages():
        out["schemas"][channel.topic] = schema
        out["channels"][channel.topic] = channel
        assert channel.topic in (SAMPLES_TOPIC, EVENTS_TOPIC), channel.topic
        out["samples" if channel.topic == SAMPLES_TOPIC else "events"].append(message)
    reader = make_reader(io.BytesIO(data))
    out["metadata"] = {m.name: m.metadata for m in reader.iter_metadata()}
    reader = make_reader(io.BytesIO(data))
    out["attachments"] = {a.name: a for a in reader.iter_attachments()}
    return out


def test_mcap_samples_equal_csv_and_hold_the_metadata(
    app_client: httpx.Client, data_dir: Path
) -> None:
    r = app_client.get("/api/runs/1/data.mcap")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-mcap"
    assert 'filename="run-000001.mcap"' in r.headers["content-disposition"]
    mc = read_mcap(r.content)
    header, rows = csv_of(data_dir, 1)
    names = SCHEMA.names
    assert header == [f"{c.name} [{c.unit}]" for c in SCHEMA.columns]
    # Every sample, bit for bit: both are the recorder's shortest-repr floats.
    got = np.array([[json.loads(m.data)[n] for n in names] for m in mc["samples"]])
    np.testing.assert_array_equal(got, rows)
    # Tools read JSON messages with a JSON Schema; units ride in the schema.
    schema = mc["schemas"][SAMPLES_TOPIC]
    assert schema.encoding == "jsonschema"
    assert mc["channels"][SAMPLES_TOPIC].message_encoding == "json"
    props = json.loads(schema.data)["properties"]
    assert list(props) == list(names)
    assert {n: p["unit"] for n, p in props.items()} == {c.name: c.unit for c in SCHEMA.columns}
    assert props["hub_angle"]["description"].endswith("[rad]")
    # log time = the run's wall-clock start + the loop time since its first row.
    meta = meta_of(data_dir, 1)
    t = rows[:, SCHEMA.index["t"]]
    log_s = np.array([m.log_time for m in mc["samples"]]) * 1e-9
    np.testing.assert_allclose(log_s, meta["started_at"] + (t - t[0]), atol=2e-6)  # µs: float64
    # Events: the gain change where it took effect, and both supervisor transitions.
    events = [json.loads(m.data) for m in mc["events"]]
    assert [e["kind"] for e in events] == ["transition", "gains", "transition"]
    gains = events[1]
    assert gains["t_s"] == pytest.approx(t[GAIN_ROW] - t[0], abs=1e-12)
    assert json.loads(gains["detail"])["gains"] == {"kp": 3.0, "kd": 0.6}
    assert gains["text"] == "gains kp=3 kd=0.6" and gains["placed"] is True
    assert gains["seq"] == 1000 + GAIN_ROW  # the recorder's loop sequence number
    assert [e["text"] for e in (events[0], events[2])] == [
        "transition IDLE → RUNNING (run)", "transition RUNNING → IDLE (run complete)",
    ]  # fmt: skip
    for topic in (SAMPLES_TOPIC, EVENTS_TOPIC):
        assert_viewer_readable(json.loads(mc["schemas"][topic].data), topic)
        assert all(
            set(json.loads(m.data)) == set(json.loads(mc["schemas"][topic].data)["properties"])
            for m in mc["samples" if topic == SAMPLES_TOPIC else "events"]
        )
    # Metadata records: controller, reference, rig, operator, gains over time, cycle stats.
    md = mc["metadata"]
    assert md["flexlab.controller"] == {"name": "joint_pd", "gains.kp": "1.5", "gains.kd": "0.6"}
    assert md["flexlab.reference"]["kind"] == "step"
    assert md["flexlab.model"]["params.name"] == "paper rig"
    assert md["flexlab.run"]["operator"] == "alice"
    assert md["flexlab.gain_history"]["1.gains.kp"] == "3.0"
    assert md["flexlab.cycle_statistics"]["n_samples"] == str(rows.shape[0])
    assert md["flexlab.units"]["tip_deflection"] == "m"
    assert "0.from" in md["flexlab.transitions"]
    attached = json.loads(mc["attachments"]["meta.json"].data)
    assert attached["run"]["controller"] == meta["controller"]
    assert attached["run"]["events"] == meta["events"]


def test_mat_columns_equal_csv_and_meta_struct(app_client: httpx.Client, data_dir: Path) -> None:
    from scipy.io import loadmat

    r = app_client.get("/api/runs/1/data.mat")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/x-matlab-data"
    assert 'filename="run-000001.mat"' in r.headers["content-disposition"]
    mat = loadmat(io.BytesIO(r.content), simplify_cells=True)
    _, rows = csv_of(data_dir, 1)
    for k, name in enumerate(SCHEMA.names):
        np.testing.assert_array_equal(mat[name], rows[:, k], err_msg=name)
    assert mat["units"]["hub_angle"] == "rad" and mat["units"]["strain_0"] == "1"
    meta = mat["meta"]
    assert meta["run"]["controller"]["name"] == "joint_pd"
    assert meta["run"]["controller"]["gains"]["kp"] == 1.5
    assert meta["run"]["operator"] == "alice"
    assert meta["run"]["model"]["params"]["name"] == "paper rig"
    history = meta["gain_history"]
    assert [h["gains"]["kp"] for h in history] == [1.5, 3.0]
    assert [e["kind"] for e in meta["timeline"]] == ["transition", "gains", "transition"]
    assert meta["cycle_statistics"]["n_samples"] == rows.shape[0]


def test_csv_export_has_units_and_the_recorded_rows(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "r2.csv"
    written = write_export(data_dir / "run-000002", "csv", out)
    assert written == [out, tmp_path / "r2.meta.json"]
    text = out.read_text()
    recorded = (data_dir / "run-000002" / "samples.csv").read_text()
    head, _, body = text.partition("\n")
    assert head.split(",")[:3] == ["t [s]", "hub_angle [rad]", "hub_rate [rad/s]"]
    assert body == recorded.partition("\n")[2]  # the rows' text unchanged
    side = json.loads((tmp_path / "r2.meta.json").read_text())
    assert side["run"]["operator"] == "bob" and side["units"]["torque"] == "N m"


@pytest.mark.parametrize("fmt", ["csv", "mcap", "mat"])
def test_zip_of_runs(app_client: httpx.Client, data_dir: Path, fmt: str) -> None:
    r = app_client.get("/api/runs/export.zip", params={"ids": "2,1", "format": fmt})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/zip"
    assert f'filename="runs-2-1-{fmt}.zip"' in r.headers["content-disposition"]
    zf = zipfile.ZipFile(io.BytesIO(r.content))
    assert zf.testzip() is None
    assert sorted(zf.namelist()) == sorted(
        [f"run-00000{i}/{n}" for i in (1, 2) for n in ("meta.json", f"run-00000{i}.{fmt}")]
        + ["index.json"]
    )
    assert [e["run_id"] for e in json.loads(zf.read("index.json"))["runs"]] == [2, 1]
    _, rows = csv_of(data_dir, 2)
    inner = zf.read(f"run-000002/run-000002.{fmt}")
    if fmt == "csv":
        got = np.loadtxt(io.StringIO(inner.decode()), delimiter=",", skiprows=1)
    elif fmt == "mcap":
        got = np.array([[json.loads(m.data)[n] for n in SCHEMA.names]
                        for m in read_mcap(inner)["samples"]])  # fmt: skip
    else:
        from scipy.io import loadmat

        mat = loadmat(io.BytesIO(inner), simplify_cells=True)
        got = np.column_stack([mat[n] for n in SCHEMA.names])
    np.testing.assert_array_equal(got, rows)
    assert json.loads(zf.read("run-000002/meta.json"))["run"]["operator"] == "bob"


@pytest.mark.parametrize(
    ("path", "status", "needle"),
    [
        ("/api/runs/export.zip?ids=1,99", 404, "no run 99"),
        ("/api/runs/export.zip?ids=1,x", 422, "ids"),
        ("/api/runs/export.zip?ids=", 422, "ids"),
        ("/api/runs/export.zip?ids=1&format=xls", 422, "format"),
        ("/api/runs/99/data.mcap", 404, "no run 99"),
        ("/api/runs/99/data.mat", 404, "no run 99"),
        ("/api/runs/0/data.mcap", 422, "run_id"),
        ("/api/runs/1/envelope?columns=hub_angle,nope", 422, "nope"),
        ("/api/runs/1/envelope?t0=1&t1=0.5", 422, "t1"),
        ("/api/runs/1/envelope?t0=nan", 422, "t0"),
        ("/api/runs/1/envelope?px=0", 422, "px"),
    ],
)
def test_bad_requests_name_the_field(
    app_client: httpx.Client, path: str, status: int, needle: str
) -> None:
    r = app_client.get(path)
    assert r.status_code == status, r.text
    body = r.json()
    assert needle in body["message"] or needle == body["field"], body


def test_envelope_overview_is_min_max_per_pixel(app_client: httpx.Client, data_dir: Path) -> None:
    px = 50
    r = app_client.get("/api/runs/1/envelope", params={"columns": "tip_angle,torque", "px": px})
    assert r.status_code == 200, r.text
    env = r.json()
    _, rows = csv_of(data_dir, 1)
    t = rows[:, SCHEMA.index["t"]] - rows[0, SCHEMA.index["t"]]
    assert env["decimated"] and env["n_rows"] == rows.shape[0]
    assert env["units"] == {"t": "s", "tip_angle": "rad", "torque": "N m"}
    # Independently: the rows whose time falls in each of px equal slices of the run.
    width = t[-1] / px
    pixel = np.minimum((t / width).astype(int), px - 1)
    for name in ("tip_angle", "torque"):
        v = rows[:, SCHEMA.index[name]]
        lo = [v[pixel == k].min() for k in range(px) if np.any(pixel == k)]
        hi = [v[pixel == k].max() for k in range(px) if np.any(pixel == k)]
        assert env["columns"][name]["min"] == lo
        assert env["columns"][name]["max"] == hi
    firsts = [t[pixel == k][0] for k in range(px) if np.any(pixel == k)]
    np.testing.assert_allclose(env["t"], firsts, rtol=0, atol=1e-12)


def test_envelope_zoom_is_full_resolution(app_client: httpx.Client, data_dir: Path) -> None:
    r = app_client.get(
        "/api/runs/1/envelope", params={"columns": "hub_angle", "t0": 0.2, "t1": 0.3}
    )
    assert r.status_code == 200, r.text
    env = r.json()
    _, rows = csv_of(data_dir, 1)
    t = rows[:, 0] - rows[0, 0]
    inside = (t >= 0.2) & (t <= 0.3)
    assert not env["decimated"] and env["n_rows"] == int(inside.sum())
    assert env["columns"]["hub_angle"]["values"] == rows[inside, SCHEMA.index["hub_angle"]].tolist()
    np.testing.assert_allclose(env["t"], t[inside], rtol=0, atol=1e-12)


def test_real_server_run_exports_compare_and_plot(live: LiveServer, operator: httpx.Client) -> None:
    """Two real runs through the whole server (loop process, recorder, the app's routers):
    the MCAP holds the CSV's rows and the live gain change; compare, plot and envelope answer."""
    ids = []
    for kp in (1.5, 3.0):
        r = operator.put(
            "/api/controller", json={"name": "joint_pd", "gains": {"kp": kp, "kd": 0.6}}
        )
        assert r.status_code == 200, r.text
        r = operator.put("/api/reference", json={"kind": "step", "amplitude": 0.3, "start": 0.1})
        assert r.status_code == 200, r.text
        r = operator.post("/api/run", json={"duration_s": 2.0})
        assert r.status_code == 200, r.text
        ids.append(r.json()["run_id"])
        if kp == 1.5:  # a live gain change during the first run
            r = operator.patch("/api/controller/gains", json={"gains": {"kp": 2.0}})
            assert r.status_code == 200, r.text
        meta = wait_run_closed(operator, ids[-1], timeout=60.0)
    first = wait_run_closed(operator, ids[0], timeout=60.0)
    assert any(e["kind"] == "gains" for e in first["events"]), first["events"]
    csv = operator.get(f"/api/runs/{ids[0]}/data.csv")
    assert csv.status_code == 200
    header, _, body = csv.text.partition("\n")
    rows = np.loadtxt(io.StringIO(body), delimiter=",", ndmin=2)
    names = [h.split(" [")[0] for h in header.split(",")]
    slow = 120.0  # [s] a first figure or export on a loaded 2-core host imports and converts
    r = operator.get(f"/api/runs/{ids[0]}/data.mcap", timeout=slow)
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-mcap"
    mc = read_mcap(r.content)
    got = np.array([[json.loads(m.data)[n] for n in names] for m in mc["samples"]])
    np.testing.assert_array_equal(got, rows)
    gains = [json.loads(m.data) for m in mc["events"] if json.loads(m.data)["kind"] == "gains"]
    assert gains and json.loads(gains[0]["detail"])["gains"]["kp"] == 2.0
    assert mc["metadata"]["flexlab.controller"]["gains.kp"] == "1.5"
    assert mc["metadata"]["flexlab.run"]["operator"] == "test operator"
    table = operator.get("/api/runs/compare", params={"ids": f"{ids[0]},{ids[1]}"}, timeout=slow)
    assert table.status_code == 200, table.text
    assert [e["gains"]["kp"] for e in table.json()["runs"]] == [1.5, 3.0]
    assert meta["metrics"]["peak_torque_nm"] == pytest.approx(
        next(r for r in table.json()["rows"] if r["key"] == "peak_torque_nm")["values"][1]
    )  # the table and the recorder's own metrics agree
    png = operator.get(f"/api/runs/{ids[1]}/plot.png", timeout=slow)
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    env = operator.get(
        f"/api/runs/{ids[1]}/envelope", params={"columns": "tip_angle", "px": 100}, timeout=slow
    )
    assert env.status_code == 200, env.text
    assert env.json()["decimated"] and len(env.json()["t"]) <= 100


def test_a_run_still_recording_exports_what_is_on_disk(tmp_path: Path) -> None:
    """No sidecar for a growing file; the CSV, the envelope and the MCAP hold the rows written
    so far, and a half-written last line is left out."""
    rec = make_recorder(tmp_path)
    rows = simulated_rows(RunSpec(kp=2.0, kd=0.7, duration=0.5))
    meta = {"controller": {"name": "joint_pd", "gains": {"kp": 2.0, "kd": 0.7}}}
    if hasattr(rec, "open"):
        run_id = rec.open(meta)
        rec.started(0)
    else:
        run_id = rec.start({**meta, "start_seq": 0})
    rows[10, SCHEMA.index["root_moment"]] = np.nan  # a non-finite value travels as null
    rec.append(rows[:300], 0)
    path = tmp_path / f"run-{run_id:06d}"
    with open(path / "samples.csv", "a") as f:
        f.write("0.301,0.1,")  # a row cut mid-way by the writer
    run = open_run(path)
    assert not run.final and ensure_sidecar(run) is None
    text = b"".join(iter_csv(run)).decode()
    got = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1)
    whole_lines = (path / "samples.csv").read_text().splitlines()[1:-1]  # header, cut row
    recorded = np.loadtxt(whole_lines, delimiter=",")
    np.testing.assert_array_equal(got, recorded)  # NaN equals NaN here
    assert got.shape[0] == 300 and np.isnan(got[10, SCHEMA.index["root_moment"]])
    env = envelope(run, ["tip_angle"], px=1000)
    assert not env.decimated and env.n_rows == 300
    np.testing.assert_array_equal(
        env.traces["tip_angle"]["values"], got[:, SCHEMA.index["tip_angle"]]
    )
    samples = [json.loads(m.data) for m in read_mcap(b"".join(iter_mcap(run)))["samples"]]
    assert len(samples) == 300 and samples[10]["root_moment"] is None
    assert samples[11]["root_moment"] == got[11, SCHEMA.index["root_moment"]]
    assert not (path / "samples.columns.npy").exists()


def test_an_empty_run_answers_everywhere(tmp_path: Path) -> None:
    """A run with no rows (the server stopped before the first one): every endpoint answers,
    with nothing to measure; a window past the end is empty, not an error."""
    rec = make_recorder(tmp_path)
    record_run(rec, RunSpec(kp=2.0, kd=0.7))
    meta = {"controller": {"name": "joint_pd", "gains": {"kp": 1.0, "kd": 0.5}}}
    if hasattr(rec, "open"):
        rec.open(meta)
        rec.started(0)
    else:
        rec.start({**meta, "start_seq": 0})
    with client_for(tmp_path) as client:  # a new recorder: the open run is now interrupted
        table = client.get("/api/runs/compare", params={"ids": "1,2"})
        assert table.status_code == 200, table.text
        assert table.json()["runs"][1]["metrics"]["n_samples"] == 0
        assert table.json()["runs"][1]["metrics"]["peak_torque_nm"] is None
        for path in ("data.mcap", "data.mat", "plot.png", "envelope"):
            r = client.get(f"/api/runs/2/{path}")
            assert r.status_code == 200, (path, r.text)
        assert read_mcap(client.get("/api/runs/2/data.mcap").content)["samples"] == []
        past = client.get("/api/runs/1/envelope", params={"t0": 1e5})
        assert past.status_code == 200 and past.json()["n_rows"] == 0


def test_sidecar_equals_the_csv_and_skips_a_malformed_line(data_dir: Path, tmp_path: Path) -> None:
    """The column file holds the CSV's rows exactly; a line with a missing cell (not written
    by this recorder, but a file may be edited) is left out, as every reader here does."""
    import shutil

    from server.envelopes import SIDECAR

    run_dir = tmp_path / "run-000001"
    shutil.copytree(data_dir / "run-000002", run_dir)
    for stale in run_dir.glob("samples.columns.*"):
        stale.unlink()
    lines = (run_dir / "samples.csv").read_text().splitlines(keepends=True)
    lines[100] = lines[100].rsplit(",", 1)[0] + "\n"  # one cell short
    (run_dir / "samples.csv").write_text("".join(lines))
    want = np.loadtxt(lines[1:100] + lines[101:], delimiter=",")
    ensure_sidecar(run_dir)
    got = np.load(run_dir / SIDECAR)
    np.testing.assert_array_equal(got.T, want)
    built = (run_dir / SIDECAR).stat().st_mtime_ns
    assert ensure_sidecar(run_dir) == run_dir / SIDECAR
    assert (run_dir / SIDECAR).stat().st_mtime_ns == built  # reused: the CSV did not change
