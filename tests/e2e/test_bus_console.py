"""The console in a real browser gets its live data over the rig's NATS bus.

Real server with its embedded nats-server, real headless chromium running the console with
the official NATS websocket client (npm ``nats.ws``, served from ``web/node_modules``). The
charts' samples must come from nats-server's websocket, not from ``/api/stream``: the page's
websockets are recorded and the server's stream hub must have no client. Then nats-server is
killed: the page says "live view reconnecting", and once the bus is back, live again with the
frames lost counted from their sequence numbers.
"""

from __future__ import annotations

import asyncio
import os
import re
import signal
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import nats
import pytest
from browser_harness import E2E_CHART_FPS, Server

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, expect  # noqa: E402

pytestmark = [
    pytest.mark.browser,
    pytest.mark.timeout(240),
    pytest.mark.skipif(
        not (Path(__file__).resolve().parents[2] / "web/node_modules/nats.ws/esm/nats.js").exists(),
        reason="web/node_modules missing: run scripts/setup (npm ci in web/)",
    ),
]

expect.set_options(timeout=30_000)  # a loaded 2-core machine; each wait ends when it holds


async def _publish_as_rig(server: Server, bus: dict, payloads: list[bytes]) -> None:
    # The rig user's password is in the embedded server's config, named on its command line
    # (`nats-server -c <conf>`, in a private runtime directory).
    cmdline = Path(f"/proc/{bus['server_pid']}/cmdline").read_bytes().split(b"\0")
    conf = Path(cmdline[cmdline.index(b"-c") + 1].decode()).read_text()
    password = re.search(r'user: "rig", password: "([^"]+)"', conf).group(1)
    nc = await nats.connect(bus["url"], user="rig", password=password)
    for p in payloads:
        await nc.publish(bus["subjects"]["samples"], p)
    await nc.flush()
    await nc.close()


def test_charts_get_their_samples_over_nats(
    server: Server, api: httpx.Client, browser: Browser
) -> None:
    bus = api.get("/api/bus").json()
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    page = context.new_page()
    sockets: list[str] = []
    errors: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"{server.url}/?fps={E2E_CHART_FPS}")
    page.wait_for_function("document.body.dataset.ready === '1'", polling=100, timeout=60_000)
    page.wait_for_function(
        "window.flexlab.stats.stream.via === 'bus' && window.flexlab.stats.stream.frames > 25"
        " && window.flexlab.ring.length > 500",
        polling=100,
    )
    expect(page.locator("#stream-state")).to_have_text("live (bus)")
    # The samples came over nats-server's websocket: no page socket to /api/stream, and the
    # server's own stream hub has no client.
    assert any(u.startswith(bus["ws_url"]) for u in sockets), sockets
    assert not any("/api/stream" in u for u in sockets), sockets
    assert api.get("/api/state").json()["stream"]["clients"] == 0
    stats = page.evaluate("({...window.flexlab.stats.stream})")
    assert stats["malformed"] == 0 and stats["connected"] is True
    # The readouts show the streamed time (a number of seconds), not the placeholder.
    expect(page.locator('#readouts dd[data-field="t"]')).to_have_text(
        re.compile(r"^\d+\.\d\d s$")
    )

    # A malformed frame on the samples subject (sent with the rig's own user, the only one
    # that may publish): the page refuses it, counts it, and draws on.
    bad = [b"not json", b'{"seq": 1, "samples": [[1]]}']
    with ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's loop
        pool.submit(asyncio.run, _publish_as_rig(server, bus, bad)).result(30)
    page.wait_for_function("window.flexlab.stats.stream.malformed === 2", polling=100)

    # nats-server dies: the page says so, then follows the restarted one.
    frames_before = stats["frames"]
    os.kill(bus["server_pid"], signal.SIGKILL)
    expect(page.locator("#stream-state")).to_have_text("live view reconnecting")
    expect(page.locator("#stream-state")).to_have_text("live (bus)")
    page.wait_for_function(
        f"window.flexlab.stats.stream.frames > {frames_before + 25}", polling=100
    )
    after = page.evaluate("({...window.flexlab.stats.stream})")
    assert after["lostFrames"] > 0  # the frames made while the bus was down
    expect(page.locator("#stats")).to_contain_text("lost")
    state = api.get("/api/state").json()
    assert state["mode"] != "FAULT" and state["loop_alive"], state
    assert errors == [], errors
    context.close()


def test_live_stream_is_the_fallback(server: Server, api: httpx.Client, browser: Browser) -> None:
    """``?live=stream`` (and a server without a bus) reads the server's own /api/stream."""
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    page = context.new_page()
    sockets: list[str] = []
    page.on("websocket", lambda ws: sockets.append(ws.url))
    page.goto(f"{server.url}/?fps={E2E_CHART_FPS}&live=stream")
    page.wait_for_function(
        "window.flexlab.stats.stream.via === 'stream' && window.flexlab.stats.stream.frames > 25",
        polling=100,
        timeout=60_000,
    )
    expect(page.locator("#stream-state")).to_have_text("live")
    assert any("/api/stream" in u for u in sockets) and not any(
        u.startswith(api.get("/api/bus").json()["ws_url"]) for u in sockets
    ), sockets
    context.close()
