"""The console's Maps panel end to end in Chromium at 1280×720: map → click → run → marker.

The operator switches the rig to joint PD, maps kp × kd (kd 0.01 is unstable at the rig's
1 ms delay, so the map holds both regions), is asked to confirm a click outside the stable
region (and declines: nothing changes), clicks a stable point (its gains reach the server),
runs it on the live sim rig and gets the measured metric as a marker beside the prediction;
the class overlay then shows that run at its gains.
"""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from browser_harness import Server

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, Page, expect  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]
expect.set_options(timeout=20_000)  # a bound for a loaded 2-core machine, not a wait
VIEWPORT = {"width": 1280, "height": 720}


def _wait(page: Page, expression: str, timeout: float = 30_000) -> Any:
    return page.wait_for_function(expression, polling=100, timeout=timeout).json_value()


def _cell(page: Page, want_stable: bool) -> dict[str, Any]:
    """A cell of the map (stable and completing, or unstable) with its centre on the canvas."""
    return page.evaluate(
        """(wantStable) => {
          const p = window.flexlab.panels.maps, m = p.map;
          const ny = m.y.values.length, nx = m.x.values.length;
          let best = null;
          for (let iy = 0; iy < ny; iy++) for (let ix = 0; ix < nx; ix++) {
            const ok = m.stable[iy][ix] && m.mode[iy][ix] === "IDLE";
            if (wantStable ? !ok : m.stable[iy][ix]) continue;
            // the stable point nearest the middle of the map
            const d = Math.abs(ix - nx / 2) + Math.abs(iy - ny / 2);
            if (best === null || d < best.d)
              best = {d, ix, iy, gx: m.x.values[ix], gy: m.y.values[iy],
                      peak: m.metrics.peak_torque_nm[iy][ix], ...p.cellCenter(ix, iy)};
          }
          return best;
        }""",
        want_stable,
    )


def test_map_click_run_marker(server: Server, browser: Browser, api: httpx.Client) -> None:
    context = browser.new_context(viewport=VIEWPORT)
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(f"{server.url}/?fps=5")
        _wait(page, "document.body.dataset.ready === '1'", 60_000)
        page.fill("#lease-name", "Mapper")
        page.click("#lease-claim")
        _wait(page, "document.body.dataset.lease === 'mine'")
        token = page.evaluate("sessionStorage.getItem('flexlab.lease.token')")
        auth = {"Authorization": f"Bearer {token}"}
        r = api.put("/api/controller", json={"name": "joint_pd", "gains": {}}, headers=auth)
        assert r.status_code == 200, r.text
        expect(page.locator("#maps-law")).to_have_text("joint pd")
        page.select_option("#maps-x-gain", "kp")
        page.select_option("#maps-y-gain", "kd")
        for sel, value in (("#maps-x-lo", "0.5"), ("#maps-x-hi", "6"), ("#maps-x-n", "6"),
                           ("#maps-y-lo", "0.01"), ("#maps-y-hi", "1"), ("#maps-y-n", "6"),
                           ("#maps-duration", "1.5")):  # fmt: skip
            page.fill(sel, value)
        page.click("#maps-compute")
        _wait(page, "window.flexlab.maps().status === 'done'", 120_000)
        expect(page.locator("#maps-status")).to_contain_text("36 points")
        canvas = page.locator("#maps-canvas")

        # outside the stable region: a confirmation, declined: the gains stay as they were
        bad = _cell(page, want_stable=False)
        assert bad is not None, "the map should hold an unstable point"
        asked: list[str] = []

        def decline(dialog: Any) -> None:
            asked.append(dialog.message)
            dialog.dismiss()

        page.once("dialog", decline)
        canvas.click(position={"x": bad["x"], "y": bad["y"]})
        _wait(page, "document.querySelector('#maps-readout').textContent.includes('unstable')")
        assert asked and "outside the stable region" in asked[0]
        assert page.evaluate("window.flexlab.maps().chosen") is None
        gains = api.get("/api/controller").json()["gains"]
        assert gains["kd"] != pytest.approx(bad["gy"])

        # a stable point: set at once, no question asked
        good = _cell(page, want_stable=True)
        assert good is not None, "the map should hold a stable point that completes"
        page.on("dialog", lambda d: (asked.append(d.message), d.dismiss()))
        n_asked = len(asked)
        canvas.click(position={"x": good["x"], "y": good["y"]})
        _wait(page, "window.flexlab.maps().chosen !== null")
        assert len(asked) == n_asked
        gains = api.get("/api/controller").json()["gains"]
        assert gains["kp"] == pytest.approx(good["gx"], rel=1e-12)
        assert gains["kd"] == pytest.approx(good["gy"], rel=1e-12)
        expect(page.locator("#maps-readout")).to_contain_text("stable")
        # the Controller card follows (its next state poll)
        kp_box = page.locator('#gain-form input[data-field="kp"]')
        page.wait_for_function(
            "(want) => Math.abs(Number(document.querySelector("
            "'#gain-form input[data-field=\"kp\"]').value) - want) < 1e-9",
            arg=good["gx"], polling=100, timeout=20_000,
        )
        assert float(kp_box.input_value()) == pytest.approx(good["gx"], rel=1e-9)

        # run it: the measured peak torque appears as a marker beside the prediction
        page.select_option("#maps-metric", "peak_torque_nm")
        expect(page.locator("#maps-run")).to_be_enabled()
        page.click("#maps-run")
        marker = _wait(page, """window.flexlab.maps().markers[0] ?? (() => {
            const line = document.querySelector('#maps-run-status');
            return line.className.includes('error') ? {error: line.textContent} : null; })()""",
                       120_000)  # fmt: skip
        assert marker.get("status") == "complete", marker
        assert (marker["ix"], marker["iy"]) == (good["ix"], good["iy"])
        # Joint PD reads only the encoder: the live sim rig runs the map's loop (the batch
        # engine matches the loop engine to 1e-8 N·m, test_batch.py) from the same rest state,
        # so the peak (the first cycle's kp·step) agrees to 1 % (the live run's reference may
        # start a cycle late, which moves the peak by far less).
        assert marker["predicted"] == pytest.approx(good["peak"], rel=1e-12)
        assert marker["measured"] == pytest.approx(marker["predicted"], rel=1e-2)
        expect(page.locator("#maps-run-status")).to_contain_text("measured")

        # the class overlay: that run, at its gains
        page.check("#maps-overlay")
        dots = _wait(page, "window.flexlab.maps().overlay.length ? window.flexlab.maps().overlay"
                           " : null")  # fmt: skip
        mine = [d for d in dots if d["id"] == marker["runId"]]
        assert mine and mine[0]["x"] == pytest.approx(good["gx"]) and mine[0]["value"] is not None
        expect(page.locator("#maps-overlay-note")).to_contain_text("recorded run")
        page.screenshot(path=str(server.data_dir / "maps.png"))
        assert not errors, errors
    finally:
        context.close()
