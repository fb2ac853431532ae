"""The console's E-STOP uses the rig core's own listener: it works while the web server is
frozen (SIGSTOP), from a real browser, cross-origin (the listener is another port).

A viewer's tab (no lease: anyone may stop the rig) loads the console, which learns the
listener's URL from ``GET /api/health``. The web process is then stopped; the button's press
must reach the listener, be answered (CORS lets the page read the answer) and leave the loop
in ESTOP, which the server reports once it is resumed.
"""

from __future__ import annotations

import os
import signal

import httpx
import pytest
from browser_harness import E2E_CHART_FPS, Server

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]


def test_console_estop_reaches_the_rig_while_the_web_server_is_frozen(
    browser: Browser, server: Server, api: httpx.Client
) -> None:
    listener = api.get("/api/health").json()["estop"]["http"]
    context = browser.new_context()
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    errors: list[str] = []
    try:
        page = context.new_page()
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(f"{server.url}/?fps={E2E_CHART_FPS}")
        page.wait_for_function("document.body.dataset.ready === '1'", timeout=60_000)
        page.wait_for_function("document.body.dataset.estopPath === 'direct'", timeout=20_000)
        assert api.get("/api/state").json()["mode"] == "IDLE"
        os.kill(server.proc.pid, signal.SIGSTOP)
        try:
            with page.expect_response(lambda r: r.url == listener, timeout=10_000) as got:
                page.locator("#estop").click()
            response = got.value
            assert response.status == 200
            body = response.json()  # readable: the listener's CORS allows the console
            assert body["mode"] == "ESTOP" and body["applied"] is True, body
        finally:
            os.kill(server.proc.pid, signal.SIGCONT)
        state = api.get("/api/state").json()
        assert state["mode"] == "ESTOP" and state["reason"] == "emergency stop", state
        assert not [e for e in errors if "CORS" in e or "estop" in e.lower()], errors
    finally:
        context.close()
