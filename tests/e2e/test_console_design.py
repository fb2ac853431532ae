"""The controller panel shows both margins when the design model is not the rig (issue 24).

A 50 g payload unknown to the design (``PUT /api/model`` with ``design: "nominal"``) makes the
default passivity PID unstable on the rig (the review's ρ = 1.0016), while the same law
designed on the truth holds it: the panel must say so, both of them.
"""

from __future__ import annotations

import pytest
from browser_harness import E2E_CHART_FPS

from devkit.live_server import LECTURER_TOKEN

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

LECTURER = {"Authorization": f"Bearer {LECTURER_TOKEN}"}  # may operate at any time


def test_the_panel_shows_the_live_pair_and_the_matched_design(browser, server, api) -> None:
    r = api.put("/api/controller", json={"name": "passivity_pid", "gains": {}}, headers=LECTURER)
    assert r.status_code == 200, r.text
    r = api.put("/api/model", json={"payload_mass": 0.05, "design": "nominal"}, headers=LECTURER)
    assert r.status_code == 200, r.text
    context = browser.new_context(viewport={"width": 1400, "height": 900})
    try:
        got = api.get("/api/controller", timeout=60.0).json()
        live, matched = got["margins"], got["margins_matched"]
        assert not live["stable"] and matched["stable"]  # values: test_robustness_api.py
        page = context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(f"{server.url}/?fps={E2E_CHART_FPS}")
        page.wait_for_function("document.body.dataset.ready === '1'", timeout=60_000)
        box = page.locator("#controller-margins")
        expect(box).to_contain_text("designed on the design model", timeout=30_000)
        expect(box).to_contain_text(f"unstable (|λ| {live['spectral_radius']:.5f})")
        expect(box).to_contain_text("designed on the rig's true parameters: stable")
        expect(box).to_have_attribute("data-holds", "false")  # the live pair does not hold
        assert not errors, errors
    finally:
        context.close()
        api.put("/api/model", json={"payload_mass": 0.0, "design": "truth"}, headers=LECTURER)
        api.put("/api/controller", json={"name": "joint_pd", "gains": {}}, headers=LECTURER)
