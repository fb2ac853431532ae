"""The console's Identify card in a real browser against a real server: run a sim job, read
the modes table, see the Bode plot drawn. The expected frequency is the rig's own first mode
(eigenvalues of its 5-mode model, numpy, here)."""

from __future__ import annotations

import numpy as np
import pytest
from browser_harness import E2E_CHART_FPS

from controlcore.model import FlexLinkModel

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import expect  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]


def test_identify_card_runs_a_job_and_shows_modes_with_intervals(server, browser) -> None:
    ev = np.linalg.eigvals(FlexLinkModel(None, 5).A)
    f1 = float(np.sort(np.abs(ev[ev.imag > 1e-6]))[0] / (2 * np.pi))  # 9.3659 Hz
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server.url}/?fps={E2E_CHART_FPS}")
    page.click("#identify-run")
    # A 60 s virtual experiment and the fit in the server's worker: seconds, more when loaded.
    expect(page.locator("#identify-status")).to_contain_text("done", timeout=180_000)
    rows = page.locator("#identify-modes tr")
    expect(rows).to_have_count(3)
    first = rows.nth(0).locator("td").nth(1).inner_text()  # e.g. "9.36584 ± 0.00021"
    value, pm = (float(x) for x in first.split("±"))
    assert abs(value - f1) < 0.005 * f1  # the 0.5 %
    assert 0 < pm < 0.01
    # The Bode canvas was drawn (not blank).
    inked = page.evaluate(
        """() => { const c = document.querySelector('#identify-bode');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i] > 0) n++; return n; }"""
    )
    assert inked > 1000
    assert page.locator("#identify-adopt").is_enabled()
    assert not errors, errors
    context.close()
