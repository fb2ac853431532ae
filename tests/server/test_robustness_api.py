"""A design model and a true rig that differ, through the public API (issue 24).

- ``PUT /api/model`` with ``design``: the controllers are designed on it, the rig stays the
  truth; ``GET /api/controller`` reports the margins of that live pair and, beside them, of
  the same law designed on the truth (``margins_matched``).
- ``POST /api/simulate`` with ``model.design``: a 50 g payload unknown to the design makes the
  default passivity PID diverge, at the rate its spectral radius says.
- ``GET /api/controller/robustness``: the family scan of the live controller.

Expected values come from the library called directly (``margins`` on the issue's repro) and
from the issue's independent review (ρ = 1.0016 with a 50 g payload), not from the server.
"""

from __future__ import annotations

import math

import httpx
import pytest
from server_harness import LiveServer

from controlcore.controllers import make_controller
from controlcore.margins import margins
from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from controlcore.robustness import family_margins

P = FlexLinkParams.paper()


def _direct(law: str, truth: FlexLinkParams, design: FlexLinkParams) -> float:
    ctrl = make_controller(law, model=FlexLinkModel(design, 3), dt=1e-3, delay_s=1e-3)
    return margins(FlexLinkModel(truth, 5), ctrl, 1000.0, 1e-3).spectral_radius


def test_a_design_unlike_the_rig_reports_the_live_pair(live: LiveServer, operator: httpx.Client):
    r = operator.put("/api/controller", json={"name": "passivity_pid", "gains": {}})
    assert r.status_code == 200, r.text
    r = operator.put("/api/model", json={"payload_mass": 0.05, "design": "nominal"})
    assert r.status_code == 200, r.text
    try:
        shown = r.json()
        assert shown["design"] == "nominal"
        assert shown["params"]["payload_mass"] == 0.05  # the truth
        assert shown["design_params"]["payload_mass"] == 0.0  # what the law assumes
        # the design model's total inertia is the paper rig's (physics.md: 0.0752864 kg m²),
        # the plant's has 0.05 kg × (1 m)² more
        assert shown["design_model"]["total_inertia_kg_m2"] == pytest.approx(0.0752864, abs=1e-7)
        assert shown["plant"]["total_inertia_kg_m2"] == pytest.approx(0.1252864, abs=1e-7)
        got = operator.get("/api/controller", timeout=60.0).json()
        live_pair = got["margins"]["spectral_radius"]
        matched = got["margins_matched"]["spectral_radius"]
        # the review's figure for this pair, 5 digits, and the library's to rounding
        assert live_pair == pytest.approx(1.0016, abs=1e-4)
        assert live_pair == pytest.approx(_direct("passivity_pid", P.replace(payload_mass=0.05), P),
                                          abs=1e-12)  # fmt: skip
        assert not got["margins"]["stable"]
        # designed on the truth, the same law holds the 50 g rig
        assert matched == pytest.approx(
            _direct("passivity_pid", P.replace(payload_mass=0.05), P.replace(payload_mass=0.05)),
            abs=1e-12,
        )
        assert matched < 1.0
        # an object of fields over the truth: the design believes 50 g, the truth has 50 g
        r = operator.put("/api/model", json={"design": {"payload_mass": 0.05}})
        assert r.status_code == 200, r.text
        got = operator.get("/api/controller", timeout=60.0).json()
        assert got["margins"]["spectral_radius"] == pytest.approx(matched, abs=1e-12)
        assert "margins_matched" not in got  # design = truth: one set of margins
    finally:
        r = operator.put("/api/model", json={"payload_mass": 0.0, "design": "truth"})
        assert r.status_code == 200, r.text
    assert "margins_matched" not in operator.get("/api/controller", timeout=60.0).json()


@pytest.mark.parametrize(
    ("design", "field"),
    [
        ({"payload_mass": -1.0}, "design.payload_mass"),
        ({"bogus": 1.0}, "design.bogus"),
        ("guess", "design"),
        (3, "design"),
    ],
)
def test_a_bad_design_is_refused_naming_the_field(operator: httpx.Client, design, field):
    r = operator.put("/api/model", json={"design": design})
    assert r.status_code == 422, r.text
    assert r.json()["field"] == field, r.json()
    r = operator.post(
        "/api/simulate", json={"duration_s": 0.1, "model": {"design": design}}, timeout=60.0
    )
    assert r.status_code == 422, r.text
    assert r.json()["field"] == f"model.{field}", r.json()


def test_simulate_with_a_payload_unknown_to_the_design_diverges(live: LiveServer):
    with httpx.Client(base_url=live.url, timeout=120.0) as http:

        def simulate(design: str) -> dict:
            r = http.post(
                "/api/simulate",
                json={
                    "controller": {"name": "passivity_pid", "gains": {}},
                    "reference": {"kind": "step", "amplitude": 1.57},
                    "duration_s": 5.0,
                    "model": {"payload_mass": 0.05, "design": design},
                    "fields": ["torque"],
                },
            )
            assert r.status_code == 200, r.text
            return r.json()

        known = simulate("truth")
        assert known["mode"] == "IDLE" and known["reason"] == "run complete", known["reason"]
        unknown = simulate("nominal")
        assert unknown["mode"] == "FAULT", unknown["reason"]
        # the slow-divergence trip reads the e-folding time of the torque above 30 Hz; the
        # loop's ρ = 1.0016 per 1 ms period is an e-fold in 1 ms / ln ρ = 0.625 s. Within
        # 15 %: the trip fits 1 s of 0.1 s blocks of noisy rms.
        reason = unknown["reason"]
        assert "e-fold in" in reason, reason
        efold = float(reason.split("e-fold in ")[1].split(" s")[0])
        assert efold == pytest.approx(1e-3 / math.log(1.0016), rel=0.15)


def test_the_family_scan_of_the_live_controller(operator: httpx.Client):
    r = operator.put("/api/controller", json={"name": "strain_feedback", "gains": {}})
    assert r.status_code == 200, r.text
    r = operator.get("/api/controller/robustness", timeout=120.0)
    assert r.status_code == 200, r.text
    body = r.json()
    ours = family_margins("strain_feedback")  # the live rig's design model is the paper rig
    assert body["controller"] == "strain_feedback"
    assert body["n_plants"] == 78  # tests/controlcore/test_robustness.py counts them
    worst = body["worst"]["spectral_radius"]
    assert worst["spectral_radius"] == pytest.approx(ours.worst.spectral_radius, abs=1e-12)
    assert worst["plant"] == ours.worst.plant.to_dict()
    assert body["stable_everywhere"] == (ours.worst.spectral_radius < 1.0)
    # the nominal plant: the margins GET /api/controller reports for this rig
    nominal = body["nominal"]
    live = operator.get("/api/controller", timeout=60.0).json()["margins"]
    assert nominal["spectral_radius"] == pytest.approx(live["spectral_radius"], abs=1e-12)
    assert nominal["delay_margin_s"] == pytest.approx(live["delay_margin_s"], abs=1e-12)
    # asked again for the same controller: the same answer (from the cache)
    assert operator.get("/api/controller/robustness", timeout=120.0).json() == body
