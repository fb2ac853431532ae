"""One experiment pipeline: the same spec through ``flexlab simulate --spec``, ``POST
/api/simulate`` on a real server and ``controlcore.experiment.run_experiment`` gives the same
metrics, bit for bit (issue 15's acceptance test).

The spec file is the very JSON body POSTed to the server. Metrics are compared after a JSON
round trip (what both the CLI and the server hand out), so equal means equal floats.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from server_harness import ROOT, LiveServer, start_server

from controlcore.experiment import ExperimentSpec, run_experiment
from controlcore.simrig import SimRigConfig

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]  # the CLI runs: 600 s bound

CONTROLLER = {"name": "strain_feedback", "gains": {"kp": 3.0, "kv": 1.2, "g": 1.0}}
REFERENCES = {
    "step": {"kind": "step", "amplitude": 0.5, "start": 0.1},
    "sine": {"kind": "sine", "amplitude": 0.2617, "frequency_hz": 0.8},
    "square": {"kind": "square", "amplitude": 0.2, "frequency_hz": 0.8, "offset": 0.1},
    "chirp": {"kind": "chirp", "amplitude": 0.1, "f0_hz": 0.2, "f1_hz": 2.0, "duration": 1.5},
}
DURATION_S = 1.5


def _body(kind: str) -> dict:
    return {"controller": CONTROLLER, "reference": REFERENCES[kind], "duration_s": DURATION_S}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    # Its own server: the shared one's live model may have been changed by other tests.
    srv = start_server(tmp_path_factory.mktemp("pipeline"), viser="false")
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def cli_metrics(tmp_path_factory: pytest.TempPathFactory) -> dict[str, dict]:
    """``flexlab simulate --spec <kind>.json`` for every kind, run side by side."""
    out = tmp_path_factory.mktemp("cli")
    procs = {}
    for kind in REFERENCES:
        spec = out / f"{kind}.json"
        spec.write_text(json.dumps(_body(kind)))
        procs[kind] = subprocess.Popen(
            [sys.executable, "-m", "server.cli", "simulate", "--spec", str(spec), "--quiet",
             "--out", str(out / "runs")],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
    results = {}
    for kind, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, stderr
        results[kind] = json.loads(stdout)
    return results


@pytest.mark.parametrize("kind", list(REFERENCES))
def test_cli_api_and_run_experiment_give_identical_metrics(
    kind: str, server: LiveServer, cli_metrics: dict[str, dict]
) -> None:
    body = _body(kind)
    r = httpx.post(server.url + "/api/simulate", json=body, timeout=300)
    assert r.status_code == 200, r.text
    api = r.json()["metrics"]
    direct = run_experiment(
        ExperimentSpec(
            controller=CONTROLLER,
            reference=REFERENCES[kind],
            duration_s=DURATION_S,
            rig=SimRigConfig(),  # the paper rig: the server's live rig by default
        )
    ).metrics
    direct = json.loads(json.dumps(direct))
    cli = cli_metrics[kind]["metrics"]
    assert cli == api == direct
    # ...and they are metrics of the kind's own sort (not an empty or error dict).
    assert "metrics_error" not in direct
    expected = "step_hub_angle" if kind == "step" else "tracking_hub_angle"
    assert expected in direct, sorted(direct)
    assert direct["n_samples"] == round(DURATION_S * 1000)


def test_cli_metrics_for_every_reference_kind(cli_metrics: dict[str, dict]) -> None:
    """Issue 14 item 3: sine, square and chirp runs get tracking metrics (no metrics_error)."""
    for kind in ("sine", "square", "chirp"):
        tracking = cli_metrics[kind]["metrics"]["tracking_hub_angle"]
        # A hub that never moves has gain 0 (and an error as large as the reference): the
        # law must follow. Seen 0.49 (square, its fundamental) to 1.03 (sine) at 0.8 Hz.
        assert 0.3 < tracking["gain"] < 1.5, (kind, tracking)
        assert 0.0 < tracking["rms_error"] < 0.5, (kind, tracking)
    # The sine's error below the error of not moving at all: the reference's own rms over
    # the run (A sin(2 pi f t) on the 1 ms grid, computed here, not by the code under test).
    t = np.arange(round(DURATION_S * 1000)) * 1e-3
    sine = REFERENCES["sine"]
    still = float(
        np.sqrt(np.mean((sine["amplitude"] * np.sin(2 * np.pi * sine["frequency_hz"] * t)) ** 2))
    )
    assert cli_metrics["sine"]["metrics"]["tracking_hub_angle"]["rms_error"] < 0.8 * still
    step = cli_metrics["step"]["metrics"]["step_hub_angle"]
    # A 0.5 rad step under strain feedback ends near its target within 1.4 s.
    assert abs(cli_metrics["step"]["metrics"]["final_hub_angle_rad"] - 0.5) < 0.05, step
