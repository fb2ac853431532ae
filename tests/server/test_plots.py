"""Run and compare figures: the PNGs over a real uvicorn (size, drawn content, the traces'
colours), and the figures' texts (axis units, legend, title with controller and gains)."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import httpx
import matplotlib.colors as mcolors
import matplotlib.image as mimage
import numpy as np
import pytest
from recorded_runs import SCHEMA, RunSpec, client_for, write_runs

from server.plots import compare_figure, run_figure, write_plot
from server.run_data import open_run

SPECS = (
    RunSpec(kp=1.5, kd=0.6, gain_change_at=700),
    RunSpec(kp=4.0, kd=0.9),
    RunSpec(kp=8.0, kd=1.2),
    RunSpec(kp=3.0, kd=0.7, duration=6.0),  # 6000 rows: drawn from its envelope
)
DPI = 120


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_runs(tmp_path_factory.mktemp("runs"), SPECS)


@pytest.fixture(scope="module")
def app_client(data_dir: Path) -> Iterator[httpx.Client]:
    with client_for(data_dir) as client:
        yield client


def decode(png: bytes) -> np.ndarray:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return mimage.imread(io.BytesIO(png), format="png")[..., :3]


def pixels_of(img: np.ndarray, colour: str, tol: float = 0.03) -> int:
    """Pixels within ``tol`` of ``colour`` in every channel (line cores are drawn exact)."""
    rgb = np.array(mcolors.to_rgb(colour))
    return int(np.all(np.abs(img - rgb) < tol, axis=-1).sum())


def test_run_plot_png(app_client: httpx.Client) -> None:
    r = app_client.get("/api/runs/1/plot.png")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert 'filename="run-000001.png"' in r.headers["content-disposition"]
    img = decode(r.content)
    assert img.shape[:2] == (7 * DPI, 8 * DPI)  # 8 × 7 in at 120 dpi
    assert img.std() > 0.05  # not a blank page
    white = np.all(img > 0.98, axis=-1).mean()
    assert 0.5 < white < 0.99  # mostly paper, but drawn on
    for colour in ("tab:red", "tab:blue", "tab:green", "tab:purple"):  # tip, hub, ŵ(L), τ
        assert pixels_of(img, colour) > 200, colour


def test_compare_plot_png(app_client: httpx.Client) -> None:
    r = app_client.get("/api/runs/compare.png", params={"ids": "1,2,3", "align": "step"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    img = decode(r.content)
    assert img.shape[:2] == (9 * DPI, 9 * DPI)
    assert img.std() > 0.05
    for colour in ("C0", "C1", "C2"):  # one colour per run
        assert pixels_of(img, colour) > 200, colour
    assert pixels_of(img, "C3") < 20  # no fourth run drawn
    bad = app_client.get("/api/runs/compare.png", params={"ids": "1,2", "align": "middle"})
    assert bad.status_code == 422 and bad.json()["field"] == "align"


def test_run_figure_texts(data_dir: Path) -> None:
    fig = run_figure(open_run(data_dir / "run-000001"))
    title = fig.get_suptitle()
    assert "Run 1" in title and "joint_pd kp=1.5 kd=0.6" in title
    assert "step 0.3 rad" in title and "1 gain change" in title
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes] == [
        "angle [rad]", "tip deflection [mm]", "torque [N m]",
    ]  # fmt: skip
    assert axes[-1].get_xlabel() == "time from run start [s]"
    legend = [t.get_text() for t in axes[0].get_legend().get_texts()]
    assert legend == ["reference", "hub angle θ", "tip angle (estimate)"]
    # The gain change is marked where it took effect (row 700 at 1 kHz).
    marks = [ln.get_xdata()[0] for ln in axes[0].get_lines() if ln.get_linestyle() == ":"]
    assert marks == [pytest.approx(0.7, abs=1e-9)]


def test_long_run_drawn_from_its_envelope_keeps_the_extremes(data_dir: Path) -> None:
    """6000 rows > 2 per envelope column: drawn as min/max zig-zag, same peaks as the data."""
    run = open_run(data_dir / "run-000004")
    rows = np.loadtxt(run.csv_path, delimiter=",", skiprows=1)
    fig = run_figure(run)
    lines = {ln.get_label(): ln for ln in fig.get_axes()[0].get_lines()}
    tip = np.asarray(lines["tip angle (estimate)"].get_ydata())
    assert tip.size < rows.shape[0]  # decimated
    data = rows[:, SCHEMA.index["tip_angle"]]
    assert tip.max() == data.max() and tip.min() == data.min()
    deflection = np.asarray(fig.get_axes()[1].get_lines()[0].get_ydata())
    assert deflection.max() == pytest.approx(1e3 * rows[:, SCHEMA.index["tip_deflection"]].max())


def test_compare_figure_texts_and_cli_writer(data_dir: Path, tmp_path: Path) -> None:
    runs = [open_run(data_dir / f"run-{i:06d}") for i in (1, 2)]
    fig = compare_figure(runs)
    assert fig.get_suptitle() == "Runs 1, 2 compared"
    axes = fig.get_axes()
    assert [ax.get_ylabel() for ax in axes] == [
        "hub angle [rad]", "tip angle [rad]", "tip deflection [mm]", "torque [N m]",
    ]  # fmt: skip
    (legend,) = fig.legends  # one legend for the figure, under the axes
    assert [t.get_text() for t in legend.get_texts()] == [
        "run 1: joint_pd kp=1.5 kd=0.6",
        "run 2: joint_pd kp=4 kd=0.9",
        "reference (dashed, in the run's colour)",
    ]
    out = write_plot([data_dir / "run-000001", data_dir / "run-000002"], tmp_path / "c.png")
    assert decode(out.read_bytes()).shape[:2] == (9 * DPI, 9 * DPI)
    single = write_plot([data_dir / "run-000003"], tmp_path / "r3.png")
    assert decode(single.read_bytes()).shape[:2] == (7 * DPI, 8 * DPI)
