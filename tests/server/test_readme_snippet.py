"""The README's "Driving the rig from Python" snippet, run as written against a real server
(only the URL changed): it completes, and what it prints is what it says — the settling time
of the tip and the peak magnitude of the signed tip deflection, read back from the run's CSV."""

from __future__ import annotations

import contextlib
import io
import math
import re
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import ROOT, LiveServer, start_server

README = ROOT / "README.md"


def snippet() -> str:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Driving the rig from Python", 1)[1]
    match = re.search(r"```python\n(.*?)```", section, re.S)
    assert match, "the README lost its Python snippet"
    return match.group(1)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(tmp_path_factory.mktemp("readme"))
    yield server
    server.stop()


def test_a_fresh_server_offers_the_tours_step(live: LiveServer) -> None:
    # The console's first Run must move the arm: the tour's (and the paper's Fig. 9) 1.57 rad
    # step, not a 0 rad step whose field contradicts its "default 1.57" help.
    ref = httpx.get(live.url + "/api/reference", timeout=10).json()
    assert ref["kind"] == "step" and ref["amplitude"] == 1.57


def test_readme_snippet_prints_settling_and_the_peak_deflection(live: LiveServer) -> None:
    code = snippet().replace("http://127.0.0.1:8000", live.url)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, str(README), "exec"), {"__name__": "readme"})  # noqa: S102
    first = out.getvalue().splitlines()[0].split()
    settling, peak = float(first[0]), float(first[1])
    (run_dir,) = sorted(Path(live.data_dir).glob("run-*"))
    header = (run_dir / "samples.csv").read_text().splitlines()[0].split(",")
    rows = np.loadtxt(run_dir / "samples.csv", delimiter=",", skiprows=1, ndmin=2)
    deflection = rows[:, header.index("tip_deflection [m]")]
    assert peak == pytest.approx(np.abs(deflection).max(), rel=1e-12)
    # A 1.57 rad step bends the tip back first: the peak is the negative extreme.
    assert -deflection.min() == pytest.approx(peak, rel=1e-12)
    # README: strain feedback settles the tip in about a second (2 % band); inf = never.
    assert math.isfinite(settling) and 0.3 < settling < 2.0
