"""The class queue in the console (issue 16): two students and the lecturer, each a tab in its
own browser context (its own session storage, so its own token), against a real server with
short slots.

One story, in order: the lecturer signs in and takes the rig; Ada and Bob join (positions and
ETAs in every tab, a move by the lecturer); the lecturer hands the rig back; Ada is prompted,
confirms, runs a short step; her slot expires and Bob is prompted; Bob confirms and runs; the
lecturer preempts (Bob's run stops, he keeps the head), then releases (Bob is offered the rig
again). Every tab's view is checked against GET /api/queue, and the lecturer's sessions table
against GET /api/sessions. Waits are on conditions; the clocks are the server's settings.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from browser_harness import Server, start_server, stop_server
from playwright.sync_api import Browser, Page, expect

from devkit.live_server import LECTURER_TOKEN

# [s] one slot: short, so that the test sees it expire, and long enough for a loaded machine
# (load 10-20 seen) to confirm, extend and run in it
SLOT_S = 10.0
EXTEND_S = 5.0  # [s] the lecturer adds to Ada's slot
HANDOVER_S = 1.0  # [s] the gap after a slot (after the stop and home)
CONFIRM_S = 60.0  # [s] time to confirm: a loaded 2-core machine has taken 20 s to click
VIEWPORT = {"width": 1280, "height": 720}  # the lecture room's projector (issue 14)
CHART_FPS = 10  # [frames/s] the charts are not under test: spare the 2 cores
FLASH_TITLE = "▶ Your turn: confirm!"

expect.set_options(timeout=30_000)


@pytest.fixture(scope="module")
def class_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    s = start_server(
        tmp_path_factory.mktemp("class"),
        slot_s=str(SLOT_S),
        handover_s=str(HANDOVER_S),
        confirm_s=str(CONFIRM_S),
    )
    yield s
    code = stop_server(s)
    assert code == 0, s.tail()


@pytest.fixture(scope="module")
def rest(class_server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=class_server.url, timeout=10.0) as client:
        yield client


class Tab:
    """One console tab in its own context; its page errors are kept."""

    def __init__(self, browser: Browser, url: str, query: str = "") -> None:
        self.context = browser.new_context(viewport=VIEWPORT)
        # No 3D view: three software-WebGL clients would starve the loop on 2 cores.
        self.context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
        self.context.set_default_timeout(30_000)
        self.page: Page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(f"{url}/?fps={CHART_FPS}{query}", wait_until="commit")

    def ready(self) -> None:
        # A bound, not a wait: a loaded 2-core machine has taken tens of seconds to start a page.
        self.wait("document.body.dataset.ready === '1' && document.body.dataset.queue", 90_000)

    def wait(self, expression: str, timeout: float = 20_000) -> None:
        self.page.wait_for_function(expression, polling=100, timeout=timeout)

    def js(self, expression: str) -> Any:
        return self.page.evaluate(expression)

    def text(self, selector: str) -> str:
        return self.page.locator(selector).inner_text()

    def seconds(self, selector: str) -> float:
        """A countdown's "m:ss" in [s]."""
        return clock_s(self.text(selector))

    def counts_down(self, selector: str) -> None:
        """The countdown at ``selector`` shows a smaller value later (it ticks locally)."""
        first = self.seconds(selector)
        self.wait(
            f"(() => {{ const m = document.querySelector({selector!r})?.textContent"
            f".match(/(\\d+):(\\d\\d)/); return m && 60 * +m[1] + +m[2] < {first}; }})()",
            timeout=5_000,
        )


_T0 = time.monotonic()


def phase(name: str) -> None:
    """A timeline on stdout (shown for a failed test): where a slow machine spends its time."""
    print(f"[{time.monotonic() - _T0:7.1f} s] {name}", flush=True)


def clock_s(text: str) -> float:
    m = re.search(r"(\d+):(\d\d)", text)
    assert m, f"no m:ss in {text!r}"
    return 60 * int(m.group(1)) + int(m.group(2))


@pytest.fixture(scope="module")
def tabs(browser: Browser, class_server: Server) -> Iterator[dict[str, Tab]]:
    phase("server up")
    made = {
        "lecturer": Tab(browser, class_server.url, "&lecturer"),
        "ada": Tab(browser, class_server.url),
        "bob": Tab(browser, class_server.url),
    }
    for t in made.values():  # the three start side by side
        t.ready()
    phase("three tabs ready")
    yield made
    for t in made.values():
        t.context.close()


def wait_run_of(rest: httpx.Client, operator: str, n: int = 1, timeout: float = 15.0) -> int:
    """The id of ``operator``'s ``n``-th run, once the server has started it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        runs = rest.get("/api/runs", params={"operator": operator}).json()
        if len(runs) >= n:
            return int(sorted(r["id"] for r in runs)[n - 1])
        time.sleep(0.05)  # polling interval, bounded by the deadline
    raise AssertionError(f"no run {n} by {operator} within {timeout} s")


def queue(rest: httpx.Client) -> dict[str, Any]:
    return rest.get("/api/queue").json()


def sessions(rest: httpx.Client) -> list[dict[str, Any]]:
    r = rest.get("/api/sessions", headers={"Authorization": f"Bearer {LECTURER_TOKEN}"})
    r.raise_for_status()
    return r.json()


# Each visible element's box; "cut": its content is wider than its box and not scrollable.
BOXES = """(sels) => sels.flatMap((sel) => [...document.querySelectorAll(sel)]
  .filter((e) => e.offsetParent !== null)
  .map((e) => { const r = e.getBoundingClientRect();
    const cut = e.scrollWidth > e.clientWidth + 1 && getComputedStyle(e).overflowX === 'visible';
    return {sel, text: e.textContent.trim().slice(0, 40),
            x: r.x, y: r.y, w: r.width, h: r.height, cut}; }))"""


def inside(a: dict[str, float], b: dict[str, float], slack: float = 0.5) -> bool:
    """``a``'s box lies within ``b``'s (half a pixel for sub-pixel layout)."""
    return (
        a["x"] >= b["x"] - slack
        and a["y"] >= b["y"] - slack
        and a["x"] + a["w"] <= b["x"] + b["w"] + slack
        and a["y"] + a["h"] <= b["y"] + b["h"] + slack
    )


def layout_problems(tab: Tab, card: str, parts: list[str]) -> list[str]:
    """Every visible element of ``parts`` inside ``card``, the card inside the viewport's
    width, nothing of it cut; with the sidebar scrolled to show the card."""
    tab.page.locator(card).scroll_into_view_if_needed()
    box = tab.page.evaluate(BOXES, [card])[0]
    view = {"x": 0, "y": 0, "w": VIEWPORT["width"], "h": VIEWPORT["height"]}
    problems = [] if inside(box, view) else [f"{card} leaves the viewport: {box}"]
    for e in tab.page.evaluate(BOXES, parts):
        if not inside(e, box) or e["cut"] or e["w"] == 0:
            problems.append(f"{e['sel']} {e['text']!r} not whole inside {card}: {e} vs {box}")
    return problems


def test_join_confirm_run_expire_handover_preempt_release(
    tabs: dict[str, Tab], rest: httpx.Client, screenshots: Path
) -> None:
    lecturer, ada, bob = tabs["lecturer"], tabs["ada"], tabs["bob"]
    lp = lecturer.page

    # --- the lecturer signs in (asked once, kept for the tab) and takes the rig --------------
    expect(lp.locator("#lecturer-card")).to_be_visible()
    expect(ada.page.locator("#lecturer-card")).to_be_hidden()
    lp.fill("#lecturer-token", "not-the-token")
    lp.click("#lecturer-signin-button")
    expect(lp.locator("#lecturer-status")).to_contain_text("not the lecturer token")
    lp.fill("#lecturer-token", LECTURER_TOKEN)
    lp.click("#lecturer-signin-button")
    expect(lp.locator("#lecturer-controls")).to_be_visible()
    assert lecturer.js("sessionStorage.getItem('flexlab.lecturer.token')") == LECTURER_TOKEN
    lp.click("#lecturer-preempt")
    expect(lp.locator("#lease-status")).to_contain_text("You hold the rig (lecturer)")
    assert lecturer.js("document.body.dataset.lease") == "mine"
    assert queue(rest)["holder"]["role"] == "lecturer"
    for t in (ada, bob):
        expect(t.page.locator("#queue-holder")).to_contain_text("The lecturer holds the rig")
        expect(t.page.locator("#lease-claim")).to_have_text("Join the queue")

    phase("join")
    # --- Ada and Bob join: positions and ETAs everywhere -------------------------------------
    for t, name in ((ada, "Ada"), (bob, "Bob")):
        t.page.fill("#lease-name", name)
        t.page.click("#lease-claim")
        t.wait("document.body.dataset.queue === 'waiting'")
    q = queue(rest)
    assert [(w["name"], w["position"]) for w in q["waiting"]] == [("Ada", 1), ("Bob", 2)]
    expect(ada.page.locator("#queue-you")).to_contain_text("You are #1")
    expect(bob.page.locator("#queue-you")).to_contain_text("You are #2")
    for t in (ada, bob, lecturer):
        expect(t.page.locator("#queue-list li")).to_have_count(2)
        expect(t.page.locator("#queue-list li").nth(0)).to_contain_text("Ada")
        expect(t.page.locator("#queue-list li").nth(1)).to_contain_text("Bob")
    expect(bob.page.locator("#queue-list li.me")).to_contain_text("Bob (you)")
    # While the lecturer holds the rig, the head waits for the lecturer alone and each place
    # behind adds one slot and one handover: Bob's ETA is 10 s + 1 s = 0:11 (not counting down).
    expect(bob.page.locator("#queue-list li").nth(1)).to_contain_text("after the lecturer + 0:11")
    expect(lp.locator("#lecturer-queue li")).to_have_count(2)

    phase("move")
    # The lecturer moves Bob to the front and back again: every tab follows.
    lp.locator("#lecturer-queue li[data-name='Bob']").get_by_role(
        "button", name="Move Bob up"
    ).click()
    expect(bob.page.locator("#queue-you")).to_contain_text("You are #1")
    expect(ada.page.locator("#queue-you")).to_contain_text("You are #2")
    assert [w["name"] for w in queue(rest)["waiting"]] == ["Bob", "Ada"]
    lp.locator("#lecturer-queue li[data-name='Ada']").get_by_role(
        "button", name="Move Ada up"
    ).click()
    expect(ada.page.locator("#queue-you")).to_contain_text("You are #1")
    assert [w["name"] for w in queue(rest)["waiting"]] == ["Ada", "Bob"]

    # With a place in the queue, Run and E-STOP stay in the first screen (issue 14).
    ada.js("document.querySelector('.sidebar').scrollTop = 0")
    view = {"x": 0, "y": 0, "w": VIEWPORT["width"], "h": VIEWPORT["height"]}
    problems = [
        f"{e['sel']} not in the first viewport: {e}"
        for e in ada.page.evaluate(BOXES, ["#run", "#estop", "#queue-card"])
        if not inside(e, view)
    ]
    problems += layout_problems(ada, "#queue-card", ["#queue-card *"])
    problems += layout_problems(
        lecturer,
        "#lecturer-card",
        ["#lecturer-card button", "#lecturer-card input", "#lecturer-queue li"],
    )
    problems += layout_problems(
        ada, ".topbar", [".topbar button", ".topbar input", "#lease-status"]
    )

    phase("hand back")
    # --- the lecturer hands back: Ada is prompted (title flash, beep), Bob is not ------------
    lp.click("#lecturer-release")
    ada.wait("document.body.dataset.queue === 'offered'", timeout=15_000)
    expect(ada.page.locator("#queue-prompt")).to_be_visible()
    expect(ada.page.locator("#queue-prompt-name")).to_have_text("Ada")
    expect(bob.page.locator("#queue-prompt")).to_be_hidden()
    expect(bob.page.locator("#queue-holder")).to_contain_text("Ada's turn: confirming")
    ada.wait(f"document.title === {FLASH_TITLE!r}", timeout=3_000)
    assert ada.js("flexlab.panels.queue.beeps") >= 1
    assert 0 < ada.seconds("#queue-confirm-left") <= CONFIRM_S
    ada.counts_down("#queue-confirm-left")
    h = queue(rest)["holder"]
    assert (h["name"], h["phase"]) == ("Ada", "offered")
    problems += layout_problems(ada, "#queue-prompt", ["#queue-prompt *"])
    ada.page.screenshot(path=str(screenshots / "queue-your-turn.png"))
    lp.screenshot(path=str(screenshots / "queue-lecturer.png"))

    phase("ada confirms")
    # --- Ada confirms; the lecturer extends her slot; she runs a short step -----------------
    ada.page.click("#queue-confirm")
    ada.wait("document.body.dataset.lease === 'mine'")
    lp.fill("#lecturer-extend-s", f"{EXTEND_S:g}")
    lp.click("#lecturer-extend")
    ada.page.fill("#run-duration", "0.5")
    ada.page.click("#run")
    ada_run = wait_run_of(rest, "Ada")
    # (That the extension counted is checked on the slot's end in the sessions log.)
    expect(lp.locator("#lecturer-status")).to_contain_text("Slot extended by 0:05")
    expect(ada.page.locator("#queue-prompt")).to_be_hidden()
    ada.wait("document.title === 'FlexLink Lab'", timeout=3_000)  # the flash stopped
    expect(bob.page.locator("#queue-holder")).to_contain_text("Ada operates")
    assert bob.seconds("#queue-holder .slot-left") <= SLOT_S + EXTEND_S
    bob.counts_down("#queue-holder .slot-left")
    # Someone waits and less than 60 s are left: the warning names who comes next.
    expect(ada.page.locator("#slot-warning")).to_be_visible()
    expect(ada.page.locator("#slot-warning")).to_contain_text("Bob")

    phase("expiry")
    # --- Ada's slot expires; she is told why; Bob is prompted and confirms -------------------
    expect(ada.page.locator("#queue-notice")).to_have_attribute(
        "data-why", "expired", timeout=30_000
    )
    expect(ada.page.locator("#queue-notice")).to_be_visible()
    ada.wait("document.body.dataset.lease !== 'mine' && document.body.dataset.queue === 'observer'")
    expect(ada.page.locator("#run")).to_be_disabled()
    bob.wait("document.body.dataset.queue === 'offered'", timeout=20_000)
    expect(bob.page.locator("#queue-prompt")).to_be_visible()
    expect(ada.page.locator("#queue-prompt")).to_be_hidden()
    bob.page.click("#queue-confirm")
    bob.wait("document.body.dataset.lease === 'mine'")
    expect(ada.page.locator("#queue-holder")).to_contain_text("Bob operates")
    # Nobody waits behind Bob: his slot renews, so there is no warning.
    expect(bob.page.locator("#slot-warning")).to_be_hidden()

    phase("bob runs")
    # --- Bob runs; the lecturer preempts: the run stops, Bob keeps the head -----------------
    bob.page.fill("#run-duration", "30")
    bob.page.click("#run")
    bob_run = wait_run_of(rest, "Bob")
    bob.wait("document.body.dataset.mode === 'RUNNING'", timeout=10_000)
    lp.click("#lecturer-preempt")
    expect(bob.page.locator("#queue-notice")).to_have_attribute("data-why", "preempted")
    bob.wait(
        "document.body.dataset.queue === 'waiting' && document.body.dataset.mode !== 'RUNNING'"
    )
    assert rest.get("/api/state").json()["mode"] != "RUNNING"
    expect(bob.page.locator("#queue-you")).to_contain_text("You are #1")
    expect(bob.page.locator("#run")).to_be_disabled()
    q = queue(rest)
    assert q["holder"]["role"] == "lecturer" and [w["name"] for w in q["waiting"]] == ["Bob"]
    expect(ada.page.locator("#queue-holder")).to_contain_text("The lecturer holds the rig")

    phase("release")
    # --- the lecturer releases: Bob is offered the rig again --------------------------------
    lp.click("#lecturer-release")
    bob.wait("document.body.dataset.queue === 'offered'", timeout=15_000)
    expect(bob.page.locator("#queue-prompt")).to_be_visible()
    bob.page.click("#queue-confirm")
    bob.wait("document.body.dataset.lease === 'mine'")

    phase("pause, maintenance")
    # --- pause freezes every clock; maintenance closes the queue with a message --------------
    lp.click("#lecturer-pause")
    for t in (ada, bob):
        expect(t.page.locator("#queue-state")).to_have_text("paused")
        expect(t.page.locator("#queue-message")).to_contain_text("Paused by the lecturer")
    # Bob's slot clock stands still: its countdown has no deadline to run to.
    assert bob.js("document.querySelector('#queue-you .countdown').dataset.deadline") is None
    assert queue(rest)["paused"] is True
    lp.click("#lecturer-resume")
    expect(ada.page.locator("#queue-state")).to_have_text("open")
    lp.fill("#lecturer-maint-message", "new beam at 11:00")
    lp.check("#lecturer-maint-on")
    expect(ada.page.locator("#queue-state")).to_have_text("maintenance")
    expect(ada.page.locator("#queue-message")).to_contain_text("new beam at 11:00")
    # Maintenance takes the rig from Bob (issue 26): he keeps the head of the queue.
    expect(bob.page.locator("#queue-notice")).to_have_attribute("data-why", "maintenance")
    bob.wait("document.body.dataset.queue === 'waiting'")
    expect(ada.page.locator("#lease-claim")).to_be_disabled()
    assert queue(rest)["message"] == "new beam at 11:00"
    lp.uncheck("#lecturer-maint-on")
    expect(ada.page.locator("#queue-state")).to_have_text("open")
    expect(ada.page.locator("#lease-claim")).to_be_enabled()
    bob.wait("document.body.dataset.queue === 'offered'", timeout=15_000)  # first again
    bob.page.click("#queue-confirm")
    bob.wait("document.body.dataset.lease === 'mine'")

    phase("sessions")
    # --- the sessions log: the API and the lecturer's table agree with the story -------------
    log = sessions(rest)
    story = [(s["name"], s["ended"]) for s in log]
    assert story == [
        ("lecturer", "released"),
        ("Ada", "expired"),
        ("Bob", "preempted"),
        ("lecturer", "released"),
        ("Bob", "preempted"),  # by the maintenance
        ("Bob", None),
    ], story
    assert [r["id"] for r in log[1]["runs"]] == [ada_run]
    # It ended at its (extended) deadline, to the float's precision.
    assert log[1]["to"] - log[1]["from"] == pytest.approx(SLOT_S + EXTEND_S, abs=1e-6)
    assert [r["id"] for r in log[2]["runs"]] == [bob_run]  # stopped by the preempt
    assert rest.get(f"/api/runs/{bob_run}").json()["status"] != "recording"
    lecturer.wait(f"document.querySelectorAll('#sessions-body tr').length === {len(log)}")
    rows = lp.locator("#sessions-body tr")
    expect(rows.nth(0)).to_contain_text("in progress")  # newest first
    expect(lp.locator("#sessions-body tr[data-name='Ada']")).to_contain_text("expired")
    expect(lp.locator("#sessions-body tr[data-name='Ada']")).to_contain_text(f"#{ada_run}")
    problems += layout_problems(
        lecturer, "#sessions-card", ["#sessions-card button", "#sessions-card th"]
    )

    phase("revoke")
    # --- the lecturer revokes Bob: off the rig at once, and blocked from rejoining ----------
    problems += layout_problems(lecturer, "#lecturer-card", ["#lecturer-controls button"])
    expect(lp.locator("#lecturer-revoke")).to_be_enabled()
    lp.click("#lecturer-revoke")
    expect(bob.page.locator("#queue-notice")).to_have_attribute("data-why", "ended")
    bob.wait("document.body.dataset.lease !== 'mine'")
    expect(bob.page.locator("#run")).to_be_disabled()
    expect(lp.locator("#lecturer-revoke")).to_be_disabled()
    assert sessions(rest)[-1]["name"] == "Bob" and sessions(rest)[-1]["ended"] == "revoked"
    bob.page.fill("#lease-name", "Bob")
    bob.page.click("#lease-claim")
    # The page's own try is refused and says why (the server's message, in the toast).
    expect(bob.page.locator("#toast")).to_contain_text("removed by the lecturer")
    assert bob.js("document.body.dataset.queue") == "observer"
    r = rest.post("/api/queue", json={"name": "Bob"})
    assert r.status_code == 403 and r.json()["code"] == "blocked", r.text

    assert problems == []
    for name, t in tabs.items():
        assert t.errors == [], (name, t.errors)
