"""The console in a real browser against a real server: an operator and a viewer side by side.

One server and two browser contexts (each its own session storage, so its own lease) are
shared by the tests of this module, which run in order like a lab session: the page loads, the
operator claims the rig, tunes strain feedback and runs a step while a viewer watches, the
run is listed and downloaded, then E-STOP from the keyboard and from the viewer's button.
"""

from __future__ import annotations

import io
import json
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from browser_harness import E2E_CHART_FPS, Server

from devkit.live_server import LECTURER_TOKEN

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, Page, expect  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(240)]

# Generous: with software WebGL on a loaded 2-core machine a page may answer slowly. Waits end
# as soon as their condition holds, so a fast machine does not pay for these.
expect.set_options(timeout=20_000)

# The projector size of a lecture room (issue 14): the session runs at it, and the README's
# screenshot is taken at it.
VIEWPORT = {"width": 1280, "height": 720}
REFERENCE_KINDS = {
    "step", "ramp", "trapezoid", "sine", "square", "chirp", "minimum_jerk", "sampled",
}  # fmt: skip


class Console:
    """One console tab: its page and every console error or page error it reported."""

    def __init__(
        self,
        browser: Browser,
        url: str,
        *,
        view_3d: bool = True,
        viewport: dict[str, int] | None = None,
    ) -> None:
        self.context = browser.new_context(viewport=viewport or VIEWPORT, accept_downloads=True)
        if not view_3d:
            # The console remembers the viewer's choice of no 3D view.
            self.context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
        self.context.set_default_timeout(30_000)
        self.page: Page = self.context.new_page()
        self.errors: list[str] = []
        self.before_3d = b""  # the 3D view's pixels with the beam at rest
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        self.page.goto(f"{url}/?fps={E2E_CHART_FPS}")
        self.wait("document.body.dataset.ready === '1'", timeout=60_000)

    def js(self, expression: str) -> Any:
        return self.page.evaluate(expression)

    def wait(self, expression: str, timeout: float = 20_000) -> None:
        """Wait until a JS expression is truthy (polled every 100 ms, not per animation frame:
        with software WebGL the page may draw only a few frames per second)."""
        self.page.wait_for_function(expression, polling=100, timeout=timeout)

    def mode(self) -> str:
        return str(self.js("document.body.dataset.mode"))

    def close(self) -> None:
        self.context.close()


_T0 = time.monotonic()


def phase(name: str) -> None:
    """A timeline on stdout (shown for a failed test): where a slow machine spends its time."""
    print(f"[{time.monotonic() - _T0:7.1f} s] {name}", flush=True)


def server_mode(api: httpx.Client) -> str:
    return str(api.get("/api/state").json()["mode"])


def wait_server(api: httpx.Client, predicate: Any, timeout: float, what: str) -> float:
    """Poll the REST API until ``predicate(api)``; returns the seconds it took."""
    start = time.monotonic()
    while not predicate(api):
        if time.monotonic() - start > timeout:
            st = api.get("/api/state").json()
            raise AssertionError(
                f"{what}: not within {timeout} s; server {st['mode']} ({st['reason']}), "
                f"transitions {st['transitions'][-3:]}"
            )
        time.sleep(0.02)  # polling interval
    return time.monotonic() - start


def view_pixels(page: Page) -> bytes:
    """A screenshot of the 3D view's box (a page clip: no wait for the element to be
    "stable", which a page drawing a few frames per second may never seem)."""
    box = page.locator("#viser").bounding_box()
    assert box is not None
    return page.screenshot(clip=box)


def changed_pixels(before: bytes, after: bytes) -> int:
    from PIL import Image

    a = np.asarray(Image.open(io.BytesIO(before)).convert("RGB"), dtype=int)
    b = np.asarray(Image.open(io.BytesIO(after)).convert("RGB"), dtype=int)
    assert a.shape == b.shape
    return int((np.abs(a - b).max(axis=2) > 40).sum())


@pytest.fixture(scope="module")
def operator(browser: Browser, server: Server) -> Iterator[Console]:
    c = Console(browser, server.url)
    yield c
    c.close()


@pytest.fixture(scope="module")
def viewer(browser: Browser, server: Server, operator: Console) -> Iterator[Console]:
    """A second tab in its own context, with its 3D view switched off (as a viewer on a slow
    laptop would: one software-WebGL view is all this machine can afford next to the loop)."""
    c = Console(browser, server.url, view_3d=False)
    yield c
    c.close()


def test_console_loads_live_with_its_3d_view_and_no_error(
    operator: Console, api: httpx.Client, screenshots: Path
) -> None:
    page = operator.page
    # The live charts advance: samples arrive and frames are drawn.
    samples = operator.js("flexlab.stats.stream.samples")
    frames = operator.js("flexlab.stats.chartFrames")
    operator.wait(f"flexlab.stats.stream.samples > {samples} + 500")
    operator.wait(f"flexlab.stats.chartFrames > {frames} + 3")
    # The 3D view is viser's own client, relayed through the console's port.
    expect(page.frame_locator("#viser").locator("canvas").first).to_be_visible(timeout=60_000)
    wait_server(api, lambda a: a.get("/api/viz").json()["clients"] >= 1, 60, "viser client")
    # Controller picker and reference kinds come from the server's schemas.
    names = [c["name"] for c in api.get("/api/controllers").json()]
    options = page.locator("#controller-select option")
    expect(options).to_have_count(len(names))
    assert "strain_feedback" in options.evaluate_all("os => os.map(o => o.value)")
    kinds = set(page.locator("#reference-kind option").evaluate_all("os => os.map(o => o.value)"))
    assert kinds == REFERENCE_KINDS
    # The gain fields carry units, bounds and help from the gain schema.
    expect(page.locator("#gain-form .field")).not_to_have_count(0)
    expect(page.locator("#gain-form .units").first).to_contain_text("[")
    # Model panel: frequencies, gauges, condition number, mode shapes.
    expect(page.locator("#freq-body tr")).not_to_have_count(0)
    first_mode = page.locator("#freq-body tr").first.locator("td").nth(1).text_content()
    assert float(first_mode) > 0
    assert float(page.locator("#cond").text_content()) >= 1.0
    expect(page.locator("#gauge-positions")).to_contain_text("94.4 mm")
    page.screenshot(path=str(screenshots / "01-console-idle.png"))
    # The beam at rest, for comparing after the step; then the view goes off until the run is
    # over (on this machine software WebGL beside the 1 kHz loop pushes it into an overrun
    # FAULT; *Hide 3D* is what a viewer on a weak laptop would press too).
    operator.before_3d = view_pixels(page)
    page.click("#view-toggle")
    expect(page.locator("#viser")).to_be_hidden()
    assert operator.errors == []


def test_a_viewer_watches_read_only(viewer: Console) -> None:
    page = viewer.page
    viewer.wait("flexlab.stats.stream.samples > 500")
    expect(page.locator("#lease-status")).to_contain_text("Nobody")
    expect(page.locator("#run")).to_be_disabled()
    expect(page.locator("#gain-form input").first).to_be_disabled()
    expect(page.locator("#reference-form input").first).to_be_disabled()
    expect(page.locator("#estop")).to_be_enabled()
    # Its 3D view is off (never loaded); the charts take the room.
    expect(page.locator("#viser")).to_be_hidden()
    expect(page.locator("#live")).to_have_class("live no-3d")
    assert page.locator("#viser").get_attribute("src") == "about:blank"
    expect(page.locator("#view-toggle")).to_have_text("Show 3D")
    assert viewer.errors == []


def test_a_viewer_zooms_a_chart_by_dragging_and_returns_to_live(viewer: Console) -> None:
    page = viewer.page
    box = page.locator("#chart-angle").bounding_box()
    assert box is not None
    left, right = box["x"] + 64, box["x"] + box["width"] - 12  # the plot's margins
    y = box["y"] + box["height"] / 2
    x1, x2 = left + 0.4 * (right - left), left + 0.6 * (right - left)
    span = viewer.js("flexlab.panels.live.view.span")
    # Hovering shows the values at that time; dragging selects [t1, t2] and pauses there.
    page.mouse.move(x1, y)
    page.mouse.down()
    page.mouse.move(x2, y, steps=5)
    page.mouse.up()
    view = viewer.js("({...flexlab.panels.live.view, frozen: null})")
    assert view["paused"] is True
    assert view["t1"] - view["t0"] == pytest.approx(0.2 * span, abs=0.05 * span)
    expect(page.locator("#pause")).to_contain_text("Live")
    expect(page.locator("#span-label")).to_contain_text(f"{view['t1'] - view['t0']:.1f} s")
    # A double click goes back to the live 10 s window.
    page.mouse.dblclick(x1, y)
    viewer.wait("!flexlab.panels.live.view.paused")
    expect(page.locator("#span-label")).to_contain_text(f"{span:.1f} s window")
    assert viewer.errors == []


def claim(console: Console, name: str = "Operator") -> None:
    """Claim the lease in this tab (if it does not hold it yet)."""
    if console.js("document.body.dataset.lease") == "mine":
        return
    console.page.fill("#lease-name", name)
    console.page.click("#lease-claim")
    console.wait("document.body.dataset.lease === 'mine'")


def test_operator_runs_a_strain_feedback_step_a_viewer_sees_it(
    operator: Console, viewer: Console, api: httpx.Client, screenshots: Path
) -> None:
    page = operator.page
    phase("operator claims the lease")
    claim(operator)
    expect(viewer.page.locator("#lease-status")).to_contain_text("Operator", timeout=10_000)

    phase("strain feedback, kv")
    # Choose strain feedback and set a gain from the generated form.
    page.select_option("#controller-select", "strain_feedback")
    expect(page.locator("#gain-status")).to_contain_text("selected")
    kv = page.locator("#gain-form input[name='kv']")
    kv.fill("1.3")
    kv.press("Enter")
    expect(page.locator("#gain-status")).to_contain_text("kv = 1.3 applied")
    ctrl = api.get("/api/controller").json()
    assert ctrl["name"] == "strain_feedback" and ctrl["gains"]["kv"] == 1.3
    # A value outside the schema's bounds is refused in the page, before any request.
    kv.fill("-1")
    kv.press("Enter")
    expect(page.locator("#gain-form [data-field='kv'] .field-error")).to_contain_text("≥ 0")
    kv.fill("1.3")

    # The viewer, without the lease, cannot change gains: disabled here, refused by the server.
    expect(viewer.page.locator("#gain-form input[name='kp']")).to_be_disabled(timeout=10_000)
    # (Chromium logs the refused request as a console error: expected here, so not kept.)
    with viewer.page.expect_console_message(lambda m: "401" in m.text) as refused:
        status = viewer.js(
            "fetch('/api/controller/gains', {method: 'PATCH', headers: {'Content-Type': "
            "'application/json'}, body: JSON.stringify({gains: {kp: 9}})}).then(r => r.status)"
        )
    assert status == 401
    viewer.errors.remove(refused.value.text)
    assert api.get("/api/controller").json()["gains"]["kp"] != 9

    # A step of 0.3 rad (a gentle one: on a starved test machine a long loop stall under a
    # large torque bends the simulated beam past its fault limit), run until Stop.
    page.select_option("#reference-kind", "step")
    page.fill("#reference-form input[name='amplitude']", "0.3")
    page.fill("#run-duration", "")
    before_3d = operator.before_3d
    assert before_3d, "the first test of this module captures the 3D view at rest"
    t_before = operator.js("flexlab.ring.last('t')")
    kp = page.locator("#gain-form input[name='kp']")
    # Live tuning while running.
    kp_live = 3.2
    phase("run")
    run_id = start_run(operator, api)
    phase("running: live kp")
    kp.fill(str(kp_live))
    kp.press("Enter")
    expect(page.locator("#gain-status")).to_contain_text(f"kp = {kp_live} applied")
    assert api.get("/api/controller").json()["gains"]["kp"] == kp_live
    state = api.get("/api/state").json()
    assert state["mode"] == "RUNNING", (state["mode"], state["reason"])
    # The beam moves in the viser scene (BeamScene's state, what every client is sent).
    wait_server(api, lambda a: a.get("/api/viz").json()["hub_angle"] > 0.15, 20, "beam turned")

    phase("charts in both tabs")
    # The charts advanced through the run in both tabs, and they show the same samples.
    operator.wait("flexlab.stats.seenModes.RUNNING === true")
    viewer.wait("flexlab.stats.seenModes.RUNNING === true")
    operator.wait("flexlab.maxAbs('hub_angle') > 0.15")
    t_op = operator.js("flexlab.ring.last('t')")
    assert t_op > t_before
    viewer.wait(f"flexlab.ring.last('t') >= {t_op}")
    hub_op = operator.js(f"flexlab.valueAt('hub_angle', {t_op})")
    hub_view = viewer.js(f"flexlab.valueAt('hub_angle', {t_op})")
    assert hub_op == hub_view and hub_op != 0.0
    viewer.wait("flexlab.maxAbs('hub_angle') > 0.15")

    phase("stop")
    # Stop ends the run; it appears in the list of both tabs.
    page.click("#stop")
    wait_server(api, lambda a: server_mode(a) != "RUNNING", 10, "stopped")
    # Pause freezes the charts with the step in them (while live they move on).
    page.click("#pause")
    expect(page.locator("#pause")).to_have_attribute("aria-pressed", "true")
    frozen = operator.js("flexlab.panels.live.view.t1")

    phase("3D view back on")
    # Back on, the 3D view shows the beam where the step left it: other pixels than before.
    page.click("#view-toggle")
    expect(page.frame_locator("#viser").locator("canvas").first).to_be_visible(timeout=60_000)
    deadline = time.monotonic() + 60
    while changed_pixels(before_3d, after_3d := view_pixels(page)) <= 300:
        assert time.monotonic() < deadline, "the 3D view never showed the turned beam"
    (screenshots / "3d-before.png").write_bytes(before_3d)
    (screenshots / "3d-after-step.png").write_bytes(after_3d)
    drawn = api.get("/api/viz").json()["hub_angle"]
    # Where it is now: turned by the step's 0.3 rad, and drawn where the loop says it is.
    now = api.get("/api/state").json()["sample"]["hub_angle"]
    assert abs(drawn) > 0.15 and abs(drawn - now) < 0.01
    # Still paused: the charts did not move on while the 3D view loaded.
    assert operator.js("flexlab.panels.live.view.t1") == frozen
    assert operator.js("flexlab.ring.last('t')") > frozen
    # viser's notice about software WebGL is right for a laptop but noise in the README.
    notice = page.frame_locator("#viser").locator("[class*='Notification-closeButton']")
    if notice.count():
        notice.first.dispatch_event("click")  # wherever the narrow view put it
    shot = screenshots / "02-operator-after-step.png"
    # The README's docs/img/console.png is copied from this file by hand (never by a test).
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 0
    page.click("#pause")  # live again
    expect(page.locator("#pause")).to_have_attribute("aria-pressed", "false")
    page.click("#view-toggle")  # 3D off again for the tests that follow

    listed = f"document.querySelector(\"#runs-body tr[data-run-id='{run_id}']\") !== null"
    operator.wait(listed)
    viewer.wait(listed)
    row = page.locator(f"#runs-body tr[data-run-id='{run_id}']")
    expect(row).to_contain_text("strain feedback")

    phase("runs list, plot, CSV")
    # Its plot against the reference, and its CSV.
    row.get_by_role("button", name="Plot").click()
    expect(page.locator("#run-plot-section")).to_be_visible(timeout=20_000)
    caption = page.locator("#run-plot-caption")
    expect(caption).to_contain_text("kv=1.3", timeout=20_000)
    # The caption lists the change made during the run, with its time in the run.
    expect(caption).to_contain_text(re.compile(rf"changes: kp={kp_live} at \d+\.\d\d s"))
    with page.expect_download() as download:
        row.get_by_role("link", name="CSV").click()
    csv_text = Path(download.value.path()).read_text()
    header, *lines = csv_text.strip().splitlines()
    assert header.split(",")[:2] == ["t [s]", "hub_angle [rad]"]
    meta = api.get(f"/api/runs/{run_id}").json()
    assert len(lines) == meta["n_samples"] == meta["rows_recorded"] > 100
    # The run's counters as its record has them (issue 13 item 9).
    counters = {
        "cycles": f"{meta['cycles_executed']} / {meta['cycles_skipped']}",
        "rows": f"{meta['rows_recorded']} / {meta['samples_lost']}",
    }
    for name, text in counters.items():
        expect(row.locator(f"td[data-counter='{name}']")).to_have_text(text)
    expect(row.locator("td.run-end")).to_have_text("stopped")
    # The gain change went to the loop during the run: the run's record has it.
    changes = [e.get("changed") for e in meta["events"] if e["kind"] == "gains"]
    assert {"kp": kp_live} in changes, meta["events"]
    page.locator("#run-plot-section").scroll_into_view_if_needed()
    page.screenshot(path=str(screenshots / "03-run-plot.png"))
    viewer.page.screenshot(path=str(screenshots / "04-viewer-after-run.png"))
    assert operator.errors == [] and viewer.errors == []


def test_a_gain_edit_is_sent_once_and_bad_input_stays_in_the_page(
    operator: Console, api: httpx.Client
) -> None:
    """Enter, then leaving the field, is one edit: one PATCH, never a second one aimed at the
    controller picked next (issue 14 item 4). What is no number is refused in the page."""
    page = operator.page
    claim(operator)
    sent: list[tuple[str, str]] = []
    refused: list[int] = []

    def on_request(req: Any) -> None:
        if "/api/controller" in req.url and req.method in ("PATCH", "PUT"):
            sent.append((req.method, req.post_data or ""))

    page.on("request", on_request)
    page.on("response", lambda r: refused.append(r.status) if r.status >= 400 else None)
    if page.input_value("#controller-select") != "strain_feedback":
        page.select_option("#controller-select", "strain_feedback")
        expect(page.locator("#gain-status")).to_contain_text("strain feedback selected")
    sent.clear()
    kv = page.locator("#gain-form input[name='kv']")
    kv.fill("1.4")
    with page.expect_response(lambda r: r.url.endswith("/api/controller/gains")):
        kv.press("Enter")
    expect(page.locator("#gain-status")).to_contain_text("kv = 1.4 applied")
    # Leave the field for the controller picker (the blur that used to send it again) and
    # switch: the PUT is the only request that follows.
    page.focus("#controller-select")
    with page.expect_response(lambda r: r.request.method == "PUT"):
        page.select_option("#controller-select", "joint_pd")
    expect(page.locator("#gain-status")).to_contain_text("joint pd selected")
    assert [m for m, _ in sent] == ["PATCH", "PUT"], sent
    assert json.loads(sent[0][1]) == {"gains": {"kv": 1.4}}
    # Letters, an empty field, a half-typed exponent: a plain message at the field, no request.
    kp = page.locator("#gain-form input[name='kp']")
    field_error = page.locator("#gain-form [data-field='kp'] .field-error")
    empty = r"enter a number \(default 1\.5\)"  # Chromium keeps no letters: "abc" is ""
    bad = (("abc", empty), ("", empty), ("1e", "not a number"))
    for typed, message in bad:
        kp.fill("")
        kp.press_sequentially(typed)
        kp.press("Enter")
        expect(field_error).to_have_text(re.compile(message))
        kp.blur()
    kp.fill("1.5")  # the value it had: nothing to send
    kp.press("Enter")
    expect(field_error).to_have_text("")
    assert [m for m, _ in sent] == ["PATCH", "PUT"], sent
    assert refused == [], refused
    assert "Dictionary" not in page.locator("#controller-card").inner_text()
    page.select_option("#controller-select", "strain_feedback")
    expect(page.locator("#gain-status")).to_contain_text("strain feedback selected")
    page.remove_listener("request", on_request)


LAYOUT_SIZES = [(1280, 720), (1440, 900), (1920, 1080)]

# Every canvas plot's text boxes (chart.js notes each one it draws, in CSS px), whether its
# title was shortened, and its size.
PLOT_BOXES = """() => {
  const p = flexlab.panels;
  const plots = [...p.live.charts, p.runs.plot, p.model.plot];
  return plots.map((c) => ({
    id: c.canvas.id, title: c.title, width: c.width, height: c.height,
    boxes: c.boxes.map((b) => ({ ...b })),
  }));
}"""

# Boxes in the page (CSS px) of what must be seen whole: the element's box and whether its
# content is cut (scrollWidth beyond clientWidth).
ELEMENT_BOXES = """(sels) => sels.flatMap((sel) => [...document.querySelectorAll(sel)].map((e) => {
  const r = e.getBoundingClientRect();
  return { sel, text: e.textContent.trim(), x: r.x, y: r.y, w: r.width, h: r.height,
           shown: e.getClientRects().length > 0,  // false: display none (hidden)
           cut: e.scrollWidth > e.clientWidth + 1 || e.scrollHeight > e.clientHeight + 1 };
}))"""


def _overlap(a: dict[str, float], b: dict[str, float]) -> bool:
    return (
        a["x"] < b["x"] + b["w"]
        and b["x"] < a["x"] + a["w"]
        and a["y"] < b["y"] + b["h"]
        and b["y"] < a["y"] + a["h"]
    )


def _inside(inner: dict[str, float], outer: dict[str, float], slack: float = 0.5) -> bool:
    return (
        inner["x"] >= outer["x"] - slack
        and inner["y"] >= outer["y"] - slack
        and inner["x"] + inner["w"] <= outer["x"] + outer["w"] + slack
        and inner["y"] + inner["h"] <= outer["y"] + outer["h"] + slack
    )


def test_layout_at_lecture_room_sizes(browser: Browser, server: Server, screenshots: Path) -> None:
    """Issue 14 item 5 at 1280×720, 1440×900 and 1920×1080, measured on bounding boxes: no
    chart text clipped or overlapping, every Runs-table button whole, Run and E-STOP in the
    first viewport, the metrics on at most three lines."""
    c = Console(browser, server.url, view_3d=False)
    page = c.page
    try:
        # The 3D panel's box as it is with the view on (the column the charts share), without
        # starting its software-WebGL client beside the loop.
        page.evaluate(
            "document.querySelector('#live').classList.remove('no-3d');"
            "document.querySelector('#viser').hidden = false"
        )
        c.wait("document.querySelectorAll('#runs-body tr').length > 0")
        page.locator("#runs-body tr").first.get_by_role("button", name="Plot").click()
        expect(page.locator("#run-plot-section")).to_be_visible()
        problems: list[str] = []
        for w, h in LAYOUT_SIZES:
            page.set_viewport_size({"width": w, "height": h})
            # Every plot drawn at the new size now (not at the draw loop's next frame).
            page.evaluate(
                "window.scrollTo(0, 0); flexlab.panels.live.drawNow();"
                "flexlab.panels.runs.plot.draw(); flexlab.panels.model.plot.draw()"
            )
            page.screenshot(path=str(screenshots / f"layout-{w}x{h}.png"))
            for plot in page.evaluate(PLOT_BOXES):
                where = f"{w}×{h} {plot['id']}"
                canvas = {"x": 0, "y": 0, "w": plot["width"], "h": plot["height"]}
                boxes = plot["boxes"]
                kinds = {b["what"] for b in boxes}
                if not {"title", "xlabel", "xtick", "ytick"} <= kinds:
                    problems.append(f"{where}: drew only {sorted(kinds)}")
                for b in boxes:
                    if not _inside(b, canvas):
                        problems.append(f"{where}: {b['what']} {b['text']!r} leaves the canvas")
                    if b["what"] == "title" and b["text"] != plot["title"]:
                        problems.append(f"{where}: title cut to {b['text']!r}")
                for i, a in enumerate(boxes):
                    for b in boxes[i + 1 :]:
                        if _overlap(a, b):
                            problems.append(f"{where}: {a['text']!r} overlaps {b['text']!r}")
            viewport = {"x": 0, "y": 0, "w": w, "h": h}
            for e in page.evaluate(ELEMENT_BOXES, ["#run", "#estop", "#stop", "#reset"]):
                if not _inside(e, viewport):
                    problems.append(f"{w}×{h}: {e['sel']} not in the first viewport: {e}")
            toolbar = page.evaluate(ELEMENT_BOXES, [".chart-toolbar"])[0]
            for e in page.evaluate(ELEMENT_BOXES, [".chart-toolbar button", "#span-label"]):
                if not e["shown"]:
                    continue  # a hidden control (e.g. "Rejoin the lecturer's replay")
                if e["cut"] or not _inside(e, toolbar):
                    problems.append(f"{w}×{h}: toolbar {e['text']!r} clipped: {e}")
            page.locator("#runs-card").scroll_into_view_if_needed()
            wrap = page.evaluate(ELEMENT_BOXES, ["#runs-card .table-wrap"])[0]
            buttons = page.evaluate(ELEMENT_BOXES, ["#runs-body .run-actions .small"])
            assert buttons, "no run listed"
            for e in buttons:
                if e["cut"] or not _inside(e, wrap) or e["w"] < 30:
                    problems.append(f"{w}×{h}: runs button {e['text']!r} not whole: {e}")
            # The lines each run's metrics take (an inline span: one client rect per line).
            lines = page.evaluate(
                "[...document.querySelectorAll('#runs-body td.metrics span')]"
                ".map((s) => s.getClientRects().length)"
            )
            if max(lines) > 3:
                problems.append(f"{w}×{h}: metrics on {max(lines)} lines")
        assert not problems, "\n".join(problems)
        assert c.errors == []
    finally:
        c.close()


def start_run(operator: Console, api: httpx.Client) -> int:
    """Press Run (from IDLE, stopping a run first); returns the recorded run id.

    The server runs the shipped safety limits: a FAULT or ESTOP fails the test, with its
    reason (nothing here retries a faulted run).
    """
    page = operator.page
    token = operator.js("sessionStorage.getItem('flexlab.lease.token')")
    auth = {"Authorization": f"Bearer {token}"}
    state = api.get("/api/state").json()
    assert state["mode"] in ("IDLE", "RUNNING"), state["reason"]
    if state["mode"] == "RUNNING":
        # Through the API: the page may not have seen the mode yet (its buttons follow it).
        api.post("/api/stop", headers=auth)
        wait_server(api, lambda a: server_mode(a) == "IDLE", 10, "back to IDLE")
    page.click("#run")
    wait_server(api, lambda a: server_mode(a) != "IDLE", 30, "run started")
    # Run homes the arm first (RUNNING "homing", then IDLE "homed" for a moment, no
    # recording yet), then starts the run, whose files the recorder opened beforehand.
    wait_server(
        api,
        lambda a: (
            (st := a.get("/api/state").json())["mode"] in ("FAULT", "ESTOP")
            or (st["mode"] == "RUNNING" and st["run"].get("recorded_run_id") is not None)
        ),
        30,
        "run recorded",
    )
    state = api.get("/api/state").json()
    assert state["mode"] == "RUNNING", (state["mode"], state["reason"])
    return int(state["run"]["recorded_run_id"])


def test_space_bar_estop_stops_the_run_within_one_second(
    operator: Console, api: httpx.Client, screenshots: Path
) -> None:
    operator.page.fill("#run-duration", "")
    run_id = start_run(operator, api)
    page = operator.page
    estops: list[str] = []
    page.on("request", lambda r: estops.append(r.url) if r.url.endswith("/api/estop") else None)
    # A space typed in a number field is a space in a text box: no E-STOP (issue 14 item 6).
    page.focus("#run-duration")
    page.keyboard.press("Space")
    # Focus a button (Pause: always enabled): space must e-stop, never click the focused
    # button (Run itself is disabled while running).
    page.focus("#pause")
    assert page.evaluate("document.activeElement.id") == "pause"
    start = time.monotonic()
    with page.expect_request(lambda r: r.url.endswith("/api/estop")):
        page.keyboard.press("Space")
    elapsed = wait_server(api, lambda a: server_mode(a) == "ESTOP", 1.0, "ESTOP after space")
    assert time.monotonic() - start < 1.0, elapsed
    # Requests go out in order: had the space in the field sent one, it would be listed first.
    assert len(estops) == 1, estops
    expect(page.locator("#pause")).to_have_attribute("aria-pressed", "false")
    expect(page.locator("#mode-text")).to_have_text("ESTOP")
    state = api.get("/api/state").json()
    assert state["sample"]["torque"] == 0.0
    # A run cannot start again until reset: Run is disabled, Reset is the way on.
    expect(page.locator("#run")).to_be_disabled()
    expect(page.locator("#reset")).to_be_enabled()
    expect(page.locator("#stop")).to_be_disabled()
    page.screenshot(path=str(screenshots / "05-estop.png"))
    # The run is listed as ended by the E-STOP, not as complete.
    row = page.locator(f"#runs-body tr[data-run-id='{run_id}']")
    expect(row.locator("td.run-end")).to_contain_text("E-STOP")
    assert server_mode(api) == "ESTOP"
    # This test provoked the E-STOP: it leaves the rig as it found it (IDLE), through Reset.
    token = operator.js("sessionStorage.getItem('flexlab.lease.token')")
    r = api.post("/api/reset", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 200, r.text
    wait_server(api, lambda a: server_mode(a) == "IDLE", 10, "IDLE after reset")


def test_viewer_estop_button_stops_the_operators_run(
    operator: Console, viewer: Console, api: httpx.Client
) -> None:
    start_run(operator, api)
    expect(viewer.page.locator("#mode-text")).to_have_text("RUNNING", timeout=20_000)
    # A real mouse click at the button (not Playwright's click, which first waits for the
    # element to look stable), timed from the press to the server's ESTOP.
    box = viewer.page.locator("#estop").bounding_box()
    assert box is not None
    start = time.monotonic()
    viewer.page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    wait_server(api, lambda a: server_mode(a) == "ESTOP", 1.0, "ESTOP from the viewer")
    assert time.monotonic() - start < 1.0
    expect(operator.page.locator("#mode-text")).to_have_text("ESTOP", timeout=10_000)


def test_release_hands_the_rig_back(
    operator: Console, viewer: Console, api: httpx.Client, screenshots: Path
) -> None:
    operator.page.click("#reset")
    wait_server(api, lambda a: server_mode(a) == "IDLE", 10, "reset to IDLE")
    operator.page.click("#lease-release")
    operator.wait("document.body.dataset.lease === 'free'")
    assert api.get("/api/lease").json()["held"] is False
    expect(viewer.page.locator("#lease-status")).to_contain_text("Nobody", timeout=10_000)
    expect(operator.page.locator("#run")).to_be_disabled()
    # Both tabs kept drawing to the end. (How fast they draw is a measurement, not a pass
    # mark: it is written next to the screenshots for bench/RESULTS.md.)
    figures = {}
    for name, tab in (("operator", operator), ("viewer", viewer)):
        frames = tab.js("flexlab.stats.chartFrames")
        tab.wait(f"flexlab.stats.chartFrames > {frames} + 3")
        figures[name] = tab.js("({...flexlab.stats, drawMsMedian: flexlab.drawMsMedian()})")
    (screenshots.parent / "console-stats.json").write_text(json.dumps(figures, indent=2))
    assert operator.errors == [] and viewer.errors == []


@pytest.fixture
def module_page(browser: Browser, server: Server) -> Iterator[Page]:
    """A bare page of the console's origin (its modules import from there), a 800×300 canvas."""
    context = browser.new_context(viewport={"width": 900, "height": 400})
    page = context.new_page()
    page.goto(f"{server.url}/js/chart.js")
    page.evaluate(
        "document.body.innerHTML = "
        '\'<canvas id="c" style="width:800px;height:300px;display:block"></canvas>\''
    )
    yield page
    context.close()


# Draws 10 s of one series at 1 kHz (8× more samples than pixel columns, so the dense path)
# in pure red and returns, per plot column, the rows of red pixels and the rows where the
# signal's min and max fall.
DRAW_DENSE = """async ([freq, amp]) => {
  const { SampleRing, StripChart } = await import('/js/chart.js');
  const ring = new SampleRing(20000);
  ring.setFields(['t', 'v']);
  const rows = [];
  const f = (i) => amp * Math.sin(2 * Math.PI * freq * i / 1000);
  for (let i = 0; i < 10000; i++) rows.push([i / 1000, f(i)]);
  ring.push(rows);
  const chart = new StripChart(document.getElementById('c'), {
    title: '', unit: '', minSpan: 0.1, series: [{ key: 'v', label: '', color: '#ff0000' }],
  });
  chart.draw(ring, 0, 10);
  const r = chart.plotRect;
  const { y0, y1 } = chart.lastExtent;
  const px = chart.ctx.getImageData(0, 0, chart.canvas.width, chart.canvas.height);
  const yPix = (v) => r.y + r.h - (v - y0) * r.h / (y1 - y0);
  const out = [];
  for (let c = 1; c < r.w - 1; c++) {
    const x = Math.floor(r.x + c);
    let top = Infinity, bot = -Infinity;
    for (let y = Math.floor(r.y); y < r.y + r.h; y++) {
      const k = 4 * (y * px.width + x);
      if (px.data[k] > 180 && px.data[k + 1] < 90 && px.data[k + 2] < 90) {
        top = Math.min(top, y); bot = Math.max(bot, y);
      }
    }
    // The samples falling in this column.
    let lo = Infinity, hi = -Infinity;
    for (let i = 0; i < 10000; i++) {
      const cx = Math.floor((i / 1000) * r.w / 10);
      if (cx !== c) continue;
      lo = Math.min(lo, f(i)); hi = Math.max(hi, f(i));
    }
    out.push([top, bot, yPix(hi), yPix(lo)]);
  }
  return out;
}"""


def test_a_dense_trace_is_drawn_unbroken_where_its_samples_are(module_page: Page) -> None:
    page = module_page
    for freq in (0.5, 45.0):  # a slow move; the first mode at 45 Hz (0.6 periods a column)
        top, bot, want_top, want_bot = np.array(
            page.evaluate(DRAW_DENSE, [freq, 1.0]), dtype=float
        ).T
        # Every column is drawn: no gap in the line ...
        assert np.isfinite(top).all(), f"{freq} Hz: {np.isinf(top).sum()} empty columns"
        # ... it covers the span of the column's samples (to a pixel of antialiasing), so
        # the 45 Hz mode shows as its envelope, not as one aliased sample per column ...
        assert (top <= want_top + 1).all() and (bot >= want_bot - 1).all(), freq
        # ... and reaches no further than the line's width past that span joined to the
        # previous column's (the join keeps a steep edge unbroken).
        join_top = np.minimum(want_top, np.r_[want_top[0], want_bot[:-1]])
        join_bot = np.maximum(want_bot, np.r_[want_bot[0], want_top[:-1]])
        assert (top >= join_top - 2.5).all() and (bot <= join_bot + 2.5).all(), freq


def test_the_3d_view_pacer_spaces_frames_cancels_and_adapts(module_page: Page) -> None:
    page = module_page
    # The policy: back off while the page is below its goal, never below the floor, creep
    # back up with room to spare, hold in between.
    policy = page.evaluate(
        """async () => {
          const p = await import('/js/pacer.js');
          return {
            goal: p.CHART_GOAL_FPS, min: p.VIEW_FPS_MIN, max: p.VIEW_FPS_MAX,
            starved: p.nextViewFps(60, 12), floor: p.nextViewFps(p.VIEW_FPS_MIN, 5),
            roomy: p.nextViewFps(10, 59), top: p.nextViewFps(p.VIEW_FPS_MAX, 60),
            between: p.nextViewFps(10, p.CHART_GOAL_FPS + 5),
          };
        }"""
    )
    assert policy["starved"] < 60 and policy["floor"] == policy["min"]
    assert policy["roomy"] > 10 and policy["top"] == policy["max"]
    assert policy["between"] == 10
    # The gate on a same-origin frame's requestAnimationFrame: callbacks at most 10 times
    # a second (their timestamps at least 1/10 s apart, less the gate's 2 ms slack), a
    # cancelled callback never runs, and the frame's own loop keeps running.
    page.evaluate(
        """async () => {
          const { FramePacer } = await import('/js/pacer.js');
          const frame = document.createElement('iframe');
          document.body.appendChild(frame);
          const pacer = new FramePacer({ fps: 10, adaptive: false });
          if (!pacer.attach(frame.contentWindow)) throw new Error('not attached');
          const w = frame.contentWindow;
          window.stamps = [];
          window.cancelledRan = false;
          const id = w.requestAnimationFrame(() => { window.cancelledRan = true; });
          w.cancelAnimationFrame(id);
          const loop = (now) => { window.stamps.push(now); w.requestAnimationFrame(loop); };
          w.requestAnimationFrame(loop);
          window.pacer = pacer;
        }"""
    )
    page.wait_for_function("window.stamps.length >= 8", polling=100, timeout=30_000)
    stamps = np.array(page.evaluate("window.stamps"))
    assert np.diff(stamps).min() >= 100 - 2 - 1e-6
    assert page.evaluate("window.cancelledRan") is False
    assert page.evaluate("window.pacer.frames") >= len(stamps)


def test_the_console_paces_its_3d_view(browser: Browser, server: Server) -> None:
    """`?view_fps=` fixes the cap; the console attaches its pacer to viser's own frame."""
    c = Console(browser, server.url)
    try:
        c.page.goto(f"{server.url}/?view_fps=5")
        c.wait("document.body.dataset.ready === '1'", timeout=60_000)
        c.wait("flexlab.pacer.win !== null && flexlab.pacer.frames > 3", timeout=60_000)
        assert c.js("flexlab.pacer.win === document.querySelector('#viser').contentWindow")
        assert c.js("[flexlab.pacer.fps, flexlab.pacer.adaptive]") == [5, False]
        expect(c.page.locator("#stats")).to_contain_text("3D ≤ 5 fps")
        assert c.errors == []
    finally:
        c.close()


def test_chart_ticks_give_a_scale_and_titles_leave_room_for_the_legend(
    module_page: Page,
) -> None:
    page = module_page
    ticks = page.evaluate(
        """async () => {
          const { niceTicks } = await import('/js/chart.js');
          return [niceTicks(0, 10, 5), niceTicks(-0.55, 0.55, 2), niceTicks(-3.1, 2.9, 4)];
        }"""
    )
    assert ticks[0] == [0, 2, 4, 6, 8, 10]
    for (lo, hi), t in zip([(-0.55, 0.55), (-3.1, 2.9)], ticks[1:], strict=True):
        steps = np.diff(t)
        assert len(t) >= 2 and lo <= t[0] and t[-1] <= hi, t  # a scale, inside the range
        assert np.allclose(steps, steps[0])
        mantissa = steps[0] / 10 ** np.floor(np.log10(steps[0]))
        assert any(np.isclose(mantissa, m) for m in (1, 2, 2.5, 5)), t
    # A 560-px chart with a long title and a three-entry legend: they do not fit on one line,
    # so the legend takes a line of its own; the title is whole and nothing overlaps.
    fit = page.evaluate(
        """async () => {
          const { SampleRing, StripChart, overlaps } = await import('/js/chart.js');
          const c = document.getElementById('c');
          const ring = new SampleRing(100);
          ring.setFields(['t', 'a', 'b', 'c']);
          ring.push([[0, 0.1, 0.2, 0.3], [1, 0.2, 0.3, 0.4]]);
          const out = {};
          for (const width of [560, 800]) {
            c.style.width = `${width}px`;
            const chart = new StripChart(c, {
              title: 'Hub angle, tip angle and reference', unit: 'rad', minSpan: 0.2,
              series: ['a', 'b', 'c'].map(k => ({ key: k, label: k, color: '#00f' })),
            });
            chart.draw(ring, 0, 1);
            const b = chart.boxes;
            out[width] = {
              rows: chart.legendRows,
              title: b.find(x => x.what === 'title').text,
              legend: b.filter(x => x.what === 'legend').length,
              overlapping: b.flatMap((x, i) => b.slice(i + 1).filter(y => overlaps(x, y))).length,
              outside: b.filter(x => x.x < 0 || x.y < 0 || x.x + x.w > chart.width
                || x.y + x.h > chart.height).length,
            };
          }
          return out;
        }"""
    )
    # At 560 px: title (~260 px) + unit + legend (3 × ~100 px) exceed the ~480-px plot width.
    assert fit["560"]["rows"] == 2 and fit["800"]["rows"] == 1, fit
    for f in fit.values():
        assert f["title"] == "Hub angle, tip angle and reference", f
        assert f["legend"] == 3 and f["overlapping"] == 0 and f["outside"] == 0, f


# Synthetic run records (RunMeta summaries and one run's metadata) through the Runs panel's
# own functions: how a run ended and what its caption says.
RUN_TEXTS = """async () => {
  const { endState, metricsSummary, recordedDuration, runCaption } = await import('/js/runs.js');
  const base = { id: 1, started_at: 1000, end_reason: '' };
  const runs = {
    complete: { ...base, status: 'complete', end_reason: 'run complete' },
    fault: { ...base, status: 'faulted', end_reason: 'tip deflection limit' },
    estop: { ...base, status: 'estopped', end_reason: 'e-stop requested' },
    interrupted: { ...base, status: 'interrupted', end_reason: 'server stopped' },
    finishing: { ...base, status: 'finishing', end_reason: 'run complete' },
  };
  const out = Object.fromEntries(Object.entries(runs).map(([k, r]) => [k, endState(r)]));
  const metrics = {
    step_tip_angle: { rise_time: 0.5234, overshoot: 3.14159, settling_time: 1.2 },
    // the hub's metrics beside them (quantised): the row shows the tip's, and says so
    step_hub_angle: { rise_time: 0.644, overshoot: 0.0507, settling_time: 1.9 },
    peak_torque_nm: 2.0, peak_tip_deflection_m: 0.0123, rms_tracking_error_rad: 0.05 };
  // A run cut short after one sample (4 s asked for): its metrics have no duration.
  const oneSample = { ...base, status: 'faulted', requested_duration_s: 4, rows_recorded: 1,
                      metrics: { n_samples: 1 } };
  out.oneSample = [endState(oneSample).text, recordedDuration(oneSample)];
  out.fourSeconds = recordedDuration({ ...base, rows_recorded: 4000, requested_duration_s: 4,
                                       metrics: { duration_s: 3.9990000001 } });
  out.metrics = metricsSummary({ metrics });
  out.full = metricsSummary({ metrics }, { full: true });
  out.hubOnly = metricsSummary({ metrics: { step_hub_angle: metrics.step_hub_angle } });
  out.tracking = metricsSummary({ metrics: { rms_tracking_error_rad: 0.0412, peak_torque_nm: 1 } });
  out.caption = runCaption({
    ...runs.fault,
    controller: { name: 'strain_feedback', gains: { kp: 3, kv: 1.2, g: 1, variant: 'linear' } },
    reference: { kind: 'step', amplitude: 0.3 },
    events: [
      { kind: 'gains', wall_time: 1001.25, changed: { kp: 3.4 } },
      { kind: 'controller', wall_time: 1002.5, name: 'joint_pd', gains: { kp: 1.5, kd: 0.6 } },
      { kind: 'reference', wall_time: 1003, reference: {} },
    ],
  });
  return out;
}"""


def test_runs_panel_says_how_each_run_ended(module_page: Page) -> None:
    t = module_page.evaluate(RUN_TEXTS)
    assert (t["complete"]["text"], t["complete"]["cls"]) == ("complete", "ok")
    assert (t["fault"]["text"], t["fault"]["cls"]) == ("FAULT", "bad")
    assert t["fault"]["reason"] == "tip deflection limit"
    assert t["estop"]["text"] == "E-STOP" and t["interrupted"]["text"] == "interrupted"
    assert t["finishing"]["text"] == "finishing" and t["finishing"]["reason"] == ""
    assert t["oneSample"] == ["FAULT", "1 sample"]
    assert t["fourSeconds"] == "4"  # the recorded duration, to three significant figures
    # Three significant figures; the table's cell short, the caption with the tip in mm.
    assert t["metrics"] == "tip rise 0.523 s · OS 3.14 % · settle 1.2 s · peak τ 2 N·m"
    assert t["full"] == (
        "tip rise 0.523 s · OS 3.14 % · settle 1.2 s · rms err 0.05 rad · peak τ 2 N·m"
        " · peak tip 12.3 mm"
    )
    # A run with the hub's metrics only (no tip estimate) says so.
    assert t["hubOnly"].startswith("hub rise 0.644 s · OS 0.0507 %")
    assert t["tracking"] == "rms err 0.0412 rad · peak τ 1 N·m"
    cap = t["caption"]
    assert cap.startswith("strain feedback (kp=3, kv=1.2, g=1)")
    # The changes with their times from the run's start (wall_time − started_at).
    assert "changes: kp=3.4 at 1.25 s; → joint pd (kp=1.5, kd=0.6) at 2.50 s" in cap
    assert "step 0.3 rad" in cap and "FAULT (tip deflection limit)" in cap


def test_the_controller_panel_shows_the_loops_margins(
    browser: Browser, server: Server, api: httpx.Client
) -> None:
    """Issue 12 item 4: the margins beside the gains, red when the loop would not hold the
    rig's own delay. The paper's strain-feedback gains fed the plain filtered rate go unstable
    from about 0.35 ms of delay (the physics notes' §9), so on the 1 ms default rig they must
    show red; the default (observer-fed) gains must not."""
    lecturer = {"Authorization": f"Bearer {LECTURER_TOKEN}"}  # may operate at any time
    tab = Console(browser, server.url, view_3d=False)
    try:
        box = tab.page.locator("#controller-margins")
        for gains, bad in (
            ({}, False),
            ({"kp": 3.0, "kv": 1.2, "g": 1.0, "estimate": "filtered"}, True),
        ):
            r = api.put(
                "/api/controller",
                json={"name": "strain_feedback", "gains": gains},
                headers=lecturer,
            )
            assert r.status_code == 200, r.text
            m = api.get("/api/controller").json()["margins"]
            assert m["delay_s"] == pytest.approx(1e-3)  # the default rig's delay
            assert m["stable"] is (not bad), m
            expect(box).to_contain_text("unstable" if bad else "stable", timeout=20_000)
            expect(box).to_contain_text(f"{1000 * (m['delay_margin_s'] or 0):.2f} ms")
            expect(box).to_have_attribute("data-holds", "false" if bad else "true")
            assert ("margin-bad" in (box.get_attribute("class") or "")) is bad
    finally:
        api.put("/api/controller", json={"name": "joint_pd", "gains": {}}, headers=lecturer)
        tab.close()


@pytest.mark.parametrize(("path", "rendered"), [("/docs", ".swagger-ui .opblock"),
                                                ("/redoc", "[data-section-id]")])  # fmt: skip
def test_the_api_docs_render_with_no_network(
    browser: Browser, server: Server, path: str, rendered: str
) -> None:
    """Issue 14: /docs and /redoc work offline. Every request that leaves the server's origin
    is refused here, and the pages must still render their operations."""
    context = browser.new_context(viewport=VIEWPORT)
    origin = server.url
    elsewhere: list[str] = []

    def only_the_server(route: Any) -> None:
        if route.request.url.startswith(origin):
            route.continue_()
        else:
            elsewhere.append(route.request.url)
            route.abort()

    context.route("**/*", only_the_server)
    try:
        page = context.new_page()
        page.goto(origin + path)
        page.wait_for_selector(rendered, timeout=30_000)
        assert page.locator(rendered).count() >= 10  # the operations, not an empty shell
        # Redoc's script draws its "API docs by Redocly" badge with a logo from its CDN:
        # offline the badge has no image, and nothing else is missing.
        badge = "https://cdn.redoc.ly/redoc/logo-mini.svg"
        assert [u for u in elsewhere if u != badge] == [], elsewhere
    finally:
        context.close()
