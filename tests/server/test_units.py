"""The server's small parts without a server: settings, lease rules on a fake clock, frame
encoding, recorder recovery, reading a CSV back in bounded pieces."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

import server.recorder as recorder_module
from server.config import Settings, is_loopback
from server.recorder import PARSE_BYTES, RunRecorder, iter_csv_lines, load_csv, run_dir_name
from server.stream import encode_frame_body


@pytest.mark.parametrize("host", ["0.0.0.0", "192.168.1.20", "lab.example.org", "::"])
def test_open_host_needs_a_lecturer_token(host: str) -> None:
    with pytest.raises(ValidationError, match="LECTURER_TOKEN"):
        Settings(host=host)
    assert Settings(host=host, lecturer_token="a-long-enough-secret").host == host


@pytest.mark.parametrize("host", ["127.0.0.1", "127.0.1.1", "localhost", "::1"])
def test_loopback_hosts_need_no_token(host: str) -> None:
    assert is_loopback(host)
    assert Settings(host=host).lecturer_token is None


def test_settings_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FLEXLAB_PORT", "8123")
    monkeypatch.setenv("FLEXLAB_BACKEND_OPTIONS", '{"n_modes": 4}')
    monkeypatch.setenv("FLEXLAB_LEASE_TTL_S", "12.5")
    s = Settings()
    assert (s.port, s.backend_options, s.lease_ttl_s) == (8123, {"n_modes": 4}, 12.5)
    monkeypatch.setenv("FLEXLAB_RATE_HZ", "nan")
    with pytest.raises(ValidationError):
        Settings()


def test_frames_decimate_on_sample_numbers() -> None:
    rows = np.arange(40.0).reshape(10, 4)
    rows[3, 1] = np.nan
    body = encode_frame_body(json.dumps(["a", "b", "c", "d"]), rows, 98, 4)
    assert body is not None
    frame = json.loads('{"seq": 1' + body)
    assert frame["first_sample"] == 100  # 98, 99 are not multiples of 4
    assert [r[0] for r in frame["samples"]] == [8.0, 24.0]  # samples 100 and 104
    full = json.loads('{"seq": 1' + encode_frame_body('["a","b","c","d"]', rows, 98, 1))
    assert full["samples"][3][1] is None  # NaN travels as null
    assert encode_frame_body("[]", rows[:1], 5, 4) is None  # nothing to send


def _recorder(path: Path) -> RunRecorder:
    return RunRecorder(path, [("t", "s"), ("mode", "1")], rate_hz=1000.0)


def test_recorder_marks_a_cut_run_interrupted(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    run_id = rec.open({"reference": {"kind": "step", "amplitude": 0.1}})
    rec.started(10)
    rec.append(np.array([[5.0, 1.0], [5.001, 1.0]]), 10)
    rec.append(np.array([[5.001, 1.0], [5.002, 1.0]]), 11)  # overlap: only the new row kept
    with open(tmp_path / run_dir_name(run_id) / "samples.csv", "a") as f:
        f.write("0.003,1")  # a last line without its newline, as a crash would leave it
    # A new process finds the run still "recording".
    again = _recorder(tmp_path)
    meta = again.get(run_id)
    assert meta["status"] == "interrupted" and meta["n_samples"] == 4
    assert meta["t0_s"] == 5.0
    header = (tmp_path / run_dir_name(run_id) / "samples.csv").read_text().splitlines()[0]
    assert header == "t [s],mode [1]"  # units in the header
    names, data = load_csv(again.csv_path(run_id))
    assert names == ["t", "mode"]
    # t from 0: 5.001 - 5.0 in float64 (not 0.001 exactly), as the recorder subtracts
    np.testing.assert_array_equal(data[:3, 0], [0.0, 5.001 - 5.0, 5.002 - 5.0])
    assert again.open({}) == run_id + 1


def test_recorder_lists_finishing_and_unreadable_runs_as_interrupted(tmp_path: Path) -> None:
    rec = _recorder(tmp_path)
    a = rec.open({})
    rec.started(0)
    rec.append(np.array([[0.0, 1.0], [0.001, 1.0]]), 0)
    rec.finish({"end_seq": 1}, end_state="complete", wait=True)
    b = rec.open({})
    rec.started(0)
    rec.discard()  # a run the loop refused leaves nothing
    assert not (tmp_path / run_dir_name(b)).exists()
    c = rec.open({})
    meta_c = tmp_path / run_dir_name(c) / "meta.json"
    meta_c.write_text(json.dumps({**json.loads(meta_c.read_text()), "status": "finishing"}))
    d = c + 1
    (tmp_path / run_dir_name(d)).mkdir()
    (tmp_path / run_dir_name(d) / "meta.json").write_text('{"id": 4, "stat')  # half written
    again = _recorder(tmp_path)
    runs = {m["id"]: m for m in again.list_runs()}
    assert runs[a]["status"] == "complete"
    assert runs[a]["cycles_executed"] == 2 and runs[a]["rows_recorded"] == 2
    assert runs[c]["status"] == "interrupted"
    assert runs[d]["status"] == "interrupted" and "unreadable" in runs[d]["end_reason"]


def test_a_closed_run_gets_its_column_file_at_once(tmp_path: Path) -> None:
    """The server's close hook (``ensure_sidecar``) runs once the run is final: the first
    replay or envelope of a run then reads the binary file, not a parse of the CSV."""
    from server.run_data import SIDECAR, ensure_sidecar

    closed: list[Path] = []

    def hook(path: Path) -> None:
        closed.append(path)
        ensure_sidecar(path)

    rec = RunRecorder(tmp_path, [("t", "s"), ("mode", "1")], on_closed=hook)
    run_id = rec.open({"reference": {"kind": "step", "amplitude": 0.1}})
    rec.started(10)
    rows = np.column_stack([5.0 + 0.001 * np.arange(50), np.ones(50)])
    rec.append(rows, 10)
    rec.finish({"end_seq": 59, "end_reason": "run complete"}, wait=True)
    run_dir = tmp_path / run_dir_name(run_id)
    assert closed == [run_dir]
    assert rec.get(run_id)["status"] == "complete"  # final before the hook ran
    columns = np.load(run_dir / SIDECAR)
    # Independent of the recorder's reader: numpy's own parse of the CSV it wrote.
    from_csv = np.loadtxt(run_dir / "samples.csv", delimiter=",", skiprows=1)
    np.testing.assert_array_equal(columns, from_csv.T)


def test_a_failing_close_hook_leaves_the_run_complete(tmp_path: Path) -> None:
    def hook(path: Path) -> None:
        raise OSError(28, "No space left on device")

    rec = RunRecorder(tmp_path, [("t", "s"), ("mode", "1")], on_closed=hook)
    run_id = rec.open({})
    rec.started(0)
    rec.append(np.array([[0.0, 1.0], [0.001, 1.0]]), 0)
    rec.finish({"end_seq": 1, "end_reason": "run complete"}, wait=True)
    assert rec.get(run_id)["status"] == "complete"


def test_a_csv_is_read_back_in_pieces_no_parse_longer_than_its_budget(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """One numpy.loadtxt call holds the interpreter lock throughout, so the server's event
    loop waits for it: the rows must come back equal to one whole-file parse (numpy's own,
    the independent reference) while no call sees more than PARSE_BYTES of text (plus the
    line that crosses the budget)."""
    rng = np.random.default_rng(7)
    rows = rng.standard_normal((12_345, 5)) * 10.0 ** rng.integers(-6, 6, (12_345, 5))
    path = tmp_path / "samples.csv"
    text = "\n".join(",".join(repr(float(v)) for v in row) for row in rows)
    path.write_text("a [s],b [m],c,d,e\n" + text + "\n")
    sizes: list[int] = []
    real = np.loadtxt

    def spy(lines, *args, **kwargs):
        sizes.append(sum(len(line) + 1 for line in lines))
        return real(lines, *args, **kwargs)

    monkeypatch.setattr(recorder_module.np, "loadtxt", spy)
    names, data = load_csv(path)
    monkeypatch.undo()
    assert names == ["a", "b", "c", "d", "e"]
    np.testing.assert_array_equal(data, np.loadtxt(path, delimiter=",", skiprows=1))
    longest_line = max(len(line) + 1 for line in text.split("\n"))
    assert len(sizes) > 1 and max(sizes) <= PARSE_BYTES + longest_line, max(sizes)


def test_an_unterminated_last_line_is_kept_only_when_asked_and_whole(tmp_path: Path) -> None:
    path = tmp_path / "samples.csv"
    path.write_text("1.0,2.0\n3.0,4.0\n5.0,6")  # a crash mid-write leaves the last line open
    lines = [x for b in iter_csv_lines(path, 0, 2, 100) for x in b]
    assert lines == ["1.0,2.0", "3.0,4.0"]  # a reader of a run still being written
    kept = [x for b in iter_csv_lines(path, 0, 2, 100, unterminated=True) for x in b]
    assert kept == ["1.0,2.0", "3.0,4.0", "5.0,6"]  # the recovery of a cut run counts it
    path.write_text("1.0,2.0\n3.0,-")  # cut inside a number: not a row
    cut = [x for b in iter_csv_lines(path, 0, 2, 100, unterminated=True) for x in b]
    assert cut == ["1.0,2.0"]
