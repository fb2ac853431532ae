"""Report figures keep everything on the canvas: for 1, 2 and 6 runs with long gain strings,
the title, legend, axes labels and ticks lie inside the figure (matplotlib's own tight bbox
against the canvas), the legend covers no axes, and the axes keep most of the width. The old
per-axes legend of full gain strings ran off the left edge and squeezed the axes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from recorded_runs import RunSpec, write_runs

from server.plots import compare_figure, run_figure
from server.run_data import open_run

# A passivity-PID gain set as the console records it: every gain, long names and values.
LONG_GAINS = {
    "kp": 1.5, "kx": 0.6, "ki": 0.06, "omega_f": 400.0, "k_1": 1.0, "k_2": 1.0, "k_3": 1.0,
    "alpha": 1.0, "beta": 0.5, "integral_limit": 0.25, "observer_torque_noise": 0.0125,
    "observer_measurement_noise": 0.000443, "feedforward": True,
}  # fmt: skip
SLACK_PX = 1.0  # a text's extent rounds to whole pixels at the edge


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    specs = [RunSpec(kp=1.0 + 0.3 * k, kd=0.6, duration=0.6) for k in range(6)]
    data_dir = write_runs(tmp_path_factory.mktemp("layout"), specs)
    dirs = sorted(data_dir.glob("run-*"))
    for d in dirs:  # the recorded controller as a long passivity-PID gain set
        meta = json.loads((d / "meta.json").read_text())
        meta["controller"] = {"name": "passivity_pid", "gains": LONG_GAINS}
        (d / "meta.json").write_text(json.dumps(meta))
    return dirs


def _check_on_canvas(fig: Figure) -> None:
    FigureCanvasAgg(fig)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    canvas = fig.bbox
    tight = fig.get_tightbbox(renderer).transformed(fig.dpi_scale_trans)  # inches -> px
    assert tight.x0 >= canvas.x0 - SLACK_PX and tight.x1 <= canvas.x1 + SLACK_PX, (tight, canvas)
    assert tight.y0 >= canvas.y0 - SLACK_PX and tight.y1 <= canvas.y1 + SLACK_PX, (tight, canvas)
    axes = fig.axes
    for ax in axes:
        # The axes keep most of the width (the old legend squeezed them into a third).
        assert ax.bbox.width >= 0.7 * canvas.width, (ax.bbox.width, canvas.width)
        label = ax.yaxis.label.get_window_extent(renderer)
        assert label.x0 >= canvas.x0 - SLACK_PX, "a y label is cut at the left edge"
    legends = [*fig.legends, *(ax.get_legend() for ax in axes if ax.get_legend())]
    assert legends, "the figure says whose line is whose"
    for legend in fig.legends:  # the figure's legend sits outside every axes
        box = legend.get_window_extent(renderer)
        for ax in axes:
            assert not box.overlaps(ax.bbox), "the legend covers a panel"
    title = fig._suptitle.get_window_extent(renderer)  # noqa: SLF001 - matplotlib keeps it there
    assert title.x0 >= canvas.x0 - SLACK_PX and title.x1 <= canvas.x1 + SLACK_PX


@pytest.mark.parametrize("n", [2, 6])
def test_compare_figure_keeps_legend_title_and_axes_inside(runs: list[Path], n: int) -> None:
    fig = compare_figure([open_run(d) for d in runs[:n]])
    _check_on_canvas(fig)
    texts = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
    for d in runs[:n]:  # every run is named, its whole gain string kept (wrapped, not cut)
        run_id = int(d.name.split("-")[1])
        (entry,) = [t for t in texts if t.startswith(f"run {run_id}:")]
        assert "observer_measurement_noise=0.000443" in entry.replace("\n", " ")


def test_run_figure_title_is_whole_and_inside(runs: list[Path]) -> None:
    fig = run_figure(open_run(runs[0]))
    _check_on_canvas(fig)
    title = fig._suptitle.get_text().replace("\n", " ")  # noqa: SLF001
    assert "passivity_pid" in title and "feedforward=True" in title
