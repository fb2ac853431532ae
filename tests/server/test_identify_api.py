"""``/api/identify`` on a real server: a sim job end to end, adopt, and the refusals.

The job's frequencies are checked against the eigenvalues of the sim rig's own 5-mode model
(numpy), not against anything the server computes. A short experiment (3 periods of 5 s,
noise-free default sim rig) keeps the job to a few seconds.
"""

from __future__ import annotations

import json
import queue
from typing import Any

import httpx
import numpy as np
import pytest
from server_harness import wait_for

from controlcore.experiment import run_experiment
from controlcore.identification import (
    ExcitationConfig,
    design_excitation,
    experiment_spec,
    system_modes,
)
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.simrig import SimRigConfig
from server.cli import main
from server.identify import worker

SHORT = {"period_s": 5.0, "periods": 3}
JOB_DEADLINE_S = 180.0  # a 15 s virtual experiment + spawn + fit, on a loaded 2-core machine
ADOPT_DEADLINE_S = 120.0  # the fit and two margin scans (~2 s idle), answered synchronously


def _finish(http: httpx.Client, job_id: str) -> dict[str, Any]:
    seen: list[float] = []

    def done() -> dict[str, Any] | None:
        r = http.get(f"/api/identify/{job_id}")
        assert r.status_code == 200, r.text
        job = r.json()
        seen.append(job["progress"])
        return job if job["status"] in ("done", "failed") else None

    job = wait_for(done, JOB_DEADLINE_S, f"identification job {job_id}")
    assert seen == sorted(seen)  # progress never goes back
    return job


def test_a_sim_job_identifies_the_rig(http: httpx.Client) -> None:
    r = http.post("/api/identify", json={"excitation": SHORT, "seed": 3})
    assert r.status_code == 202, r.text
    job = r.json()
    assert job["status"] in ("queued", "running") and 0.0 <= job["progress"] <= 1.0
    job = _finish(http, job["id"])
    assert job["status"] == "done", job["error"]
    assert job["progress"] == 1.0
    res = job["result"]
    truth = [w for w, _ in system_modes(FlexLinkModel(FlexLinkParams.paper(), 5))[:3]]
    found = [m["omega_rad_s"] for m in res["fit"]["modes"]]
    np.testing.assert_allclose(found, truth, rtol=5e-3)  # the 0.5 %
    for m in res["fit"]["modes"]:
        assert m["omega_pm95"] > 0 and m["zeta_pm95"] > 0
    frf = res["frf"]
    assert frf["outputs"] == ["hub_angle", "strain_0", "strain_1", "strain_2"]
    n = len(frf["frequencies_hz"])
    assert frf["frequencies_hz"][0] == pytest.approx(2.0) and n == 291  # 2..60 Hz by 0.2 Hz
    assert all(len(c) == n for c in frf["coherence"])
    assert len(res["fitted"]["magnitude"][0]) == n
    assert [row["mode"] for row in res["comparison"]] == [1, 2, 3]


def test_adopt_a_payload_the_design_does_not_know(http: httpx.Client) -> None:
    r = http.post(
        "/api/identify",
        json={"excitation": SHORT, "model": {"payload_mass": 0.05}, "seed": 1},
    )
    assert r.status_code == 202, r.text
    job = _finish(http, r.json()["id"])
    assert job["status"] == "done", job["error"]
    r = http.post(f"/api/identify/{job['id']}/adopt", json={"apply": True})
    assert r.status_code == 401, r.text  # making it the design model needs the lease
    r = http.post(
        f"/api/identify/{job['id']}/adopt",
        json={"apply": False, "laws": ["passivity_pid"]},
        timeout=ADOPT_DEADLINE_S,
    )
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["adopted"]["fitted"]["payload_mass"] == pytest.approx(0.05, abs=2e-3)
    assert out["margins_plant"] == "sim rig truth"
    assert out["margins_after"]["passivity_pid"]["spectral_radius"] < 1.0
    assert out["applied"] is False


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"excitation": {"torque_amplitude_nm": 3.0}}, "excitation.torque_amplitude_nm"),
        ({"excitation": {"periods": 1}}, "excitation.periods"),
        ({"model": {"payload_mass": -1.0}}, "model.payload_mass"),
        ({"rig": "bench"}, "rig"),
        ({"n_modes": 9}, "n_modes"),
    ],
)
def test_bad_requests_name_the_field(http: httpx.Client, body: dict, field: str) -> None:
    r = http.post("/api/identify", json=body)
    assert r.status_code == 422, r.text
    err = r.json()
    assert err["field"] == field and err["code"] and err["message"]


def test_unknown_jobs_and_the_live_rig_without_a_lease(http: httpx.Client) -> None:
    r = http.get("/api/identify/nosuchjob")
    assert r.status_code == 404 and r.json()["field"] == "id"
    r = http.post("/api/identify/nosuchjob/adopt", json={"apply": False})
    assert r.status_code == 404
    r = http.post("/api/identify", json={"rig": "live"})
    assert r.status_code == 401
    assert http.get("/api/health").status_code == 200  # and the server goes on


def test_a_live_job_runs_on_the_rig_and_restores_the_controller(
    http: httpx.Client, operator: httpx.Client
) -> None:
    """On the sim backend the "live" rig is the server's real-time sim rig: a 9 s recorded
    run under the weak PD (3 periods of 3 s: lines 1/3 Hz apart, still a few per resonance),
    analysed like a sim job; afterwards the previous law is back."""
    before = operator.get("/api/controller").json()["name"]
    live_short = {"period_s": 3.0, "periods": 3}
    r = operator.post("/api/identify", json={"rig": "live", "excitation": live_short})
    assert r.status_code == 202, r.text
    job = _finish(http, r.json()["id"])
    assert job["status"] == "done", job["error"]
    truth = [w for w, _ in system_modes(FlexLinkModel(FlexLinkParams.paper(), 5))[:3]]
    found = [m["omega_rad_s"] for m in job["result"]["fit"]["modes"]]
    np.testing.assert_allclose(found, truth, rtol=5e-3)
    assert job["result"]["run"]["rig"] == "live"
    assert operator.get("/api/controller").json()["name"] == before


def test_flexlab_identify_writes_json_and_a_bode_png(tmp_path) -> None:
    code = main(["identify", "--out", str(tmp_path), "--periods", "3", "--period-s", "5",
                 "--payload", "0.05", "--quiet"])  # fmt: skip
    assert code == 0
    result = json.loads((tmp_path / "identify.json").read_text())
    truth = [w for w, _ in system_modes(FlexLinkModel(FlexLinkParams(payload_mass=0.05), 5))[:3]]
    found = [m["omega_rad_s"] for m in result["fit"]["modes"]]
    np.testing.assert_allclose(found, truth, rtol=5e-3)
    png = (tmp_path / "identify.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000  # a drawn figure, not a stub
    assert main(["identify", "--out", str(tmp_path), "--amplitude", "5", "--quiet"]) == 2


def test_a_recorded_run_is_analysed_like_a_sim_job() -> None:
    """The live path's second half without a real-time run: the columns a recording holds
    (here from the loop engine in virtual time) go through the worker's analysis task."""
    cfg = ExcitationConfig(**SHORT)
    exc = design_excitation(cfg, FlexLinkModel(None, 5))
    run = run_experiment(experiment_spec(exc, SimRigConfig(gauge_noise_v=0.005), seed=2))
    names = ["hub_angle", "torque", "reference", "strain_0", "strain_1", "strain_2"]
    task = {
        "kind": "analyse",
        "columns": {"t": run.t.tolist(), **{n: run[n].tolist() for n in names}},
        "meta": {"rig": "live"},
        "excitation": cfg.model_dump(mode="json"),
        "design": FlexLinkParams.paper().to_dict(),
        "delay_s": 1e-3,
        "n_modes": 3,
    }
    out: queue.Queue = queue.Queue()
    worker(task, out)
    kind, result = out.get_nowait()
    assert kind == "result", result
    truth = [w for w, _ in system_modes(FlexLinkModel(None, 5))[:3]]
    np.testing.assert_allclose([m["omega_rad_s"] for m in result["fit"]["modes"]], truth,
                               rtol=5e-3)  # fmt: skip
    # Too short a recording is refused with a reason, not a crash.
    task["columns"] = {k: v[:5000] for k, v in task["columns"].items()}
    worker(task, out)
    kind, error = out.get_nowait()
    assert kind == "error" and "samples" in error["message"]


def test_flexlab_help_lists_identify(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    assert "identify the simulated rig" in capsys.readouterr().out
