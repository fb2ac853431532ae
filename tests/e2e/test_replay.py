"""Replay of recorded runs in the console, in a real browser against a real server.

Two runs are recorded through the API first (a step with a live gain change and a controller
switch in it, and a shorter step), so what the page replays is what the recorder wrote: every
expected value here comes from the run's CSV and meta.json read in the test. Then, in order:
a student's tab replays run 1 in the live charts and its own 3D view (the tip the server's
scene draws for that tab at a scrubbed time equals the CSV's tip at that time), plays it at
0.25×, 1× and 4×, pauses, and steps to each recorded event; the lecturer's tab shows run 2 to
everyone, the student's tab follows, goes back to live and rejoins; and E-STOP works during a
replay.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from browser_harness import E2E_CHART_FPS, Server

from devkit.live_server import LECTURER_TOKEN, wait_for, wait_run_closed

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, Page, expect  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]
expect.set_options(timeout=20_000)  # waits end as soon as their condition holds

VIEWPORT = {"width": 1280, "height": 720}
LECTURER = {"Authorization": f"Bearer {LECTURER_TOKEN}"}


# --- the runs, and what their files say ---------------------------------------------------


def _loop_t(api: httpx.Client) -> float:
    return float(api.get("/api/state").json()["sample"]["t"])


def _record(
    api: httpx.Client, auth: dict[str, str], duration_s: float, amplitude: float, changes: bool
) -> int:
    """One step run to ``amplitude`` [rad] at 0.1 s; with ``changes`` a gain change ~0.6 s
    and a controller switch ~1.2 s in (their times do not matter: the recorder notes the row
    each took effect at)."""
    # One run: a FAULT fails the test (no retries).
    if api.get("/api/state").json()["mode"] != "IDLE":
        api.post("/api/reset", headers=auth)
        wait_for(lambda: api.get("/api/state").json()["mode"] == "IDLE", 10, "IDLE")
    r = api.put(
        "/api/controller", json={"name": "joint_pd", "gains": {"kp": 2.0, "kd": 0.5}},
        headers=auth,
    )  # fmt: skip
    assert r.status_code == 200, r.text
    step = {"kind": "step", "amplitude": amplitude, "start": 0.1}
    r = api.put("/api/reference", json=step, headers=auth)
    assert r.status_code == 200, r.text
    r = api.post("/api/run", json={"duration_s": duration_s, "home": False}, headers=auth)
    assert r.status_code == 200, r.text
    run_id = int(r.json()["run_id"])
    if changes:
        t0 = _loop_t(api)
        wait_for(lambda t0=t0: _loop_t(api) > t0 + 0.6, 10, "0.6 s into the run")
        r = api.patch("/api/controller/gains", json={"gains": {"kp": 4.0}}, headers=auth)
        assert r.status_code == 200, r.text
        wait_for(lambda t0=t0: _loop_t(api) > t0 + 1.2, 10, "1.2 s into the run")
        r = api.put("/api/controller", json={"name": "passivity_pid"}, headers=auth)
        assert r.status_code == 200, r.text
    meta = wait_run_closed(api, run_id, timeout=30)
    assert meta["end_reason"] == "run complete", (meta["end_reason"], meta["faults"])
    return run_id


class RunFile:
    """A recorded run read from its files alone: the CSV's rows and meta.json."""

    def __init__(self, data_dir: Path, run_id: int) -> None:
        folder = data_dir / f"run-{run_id:06d}"
        with open(folder / "samples.csv", newline="") as f:
            reader = csv.reader(f)
            self.names = [c.split(" [")[0].strip() for c in next(reader)]
            self.rows = []
            for r in reader:
                try:
                    self.rows.append([float(x) for x in r])
                except ValueError:  # a units row
                    continue
        self.meta = json.loads((folder / "meta.json").read_text())
        self.it = self.names.index("t")
        self.t0 = self.rows[0][self.it]
        self.duration_s = self.rows[-1][self.it] - self.t0

    def t(self, k: int) -> float:
        """[s] of row k from the first row."""
        return self.rows[k][self.it] - self.t0

    def at(self, t_s: float) -> dict[str, float]:
        """The last row at or before t_s [s from the first row]; its ``t`` made relative."""
        k = max(i for i in range(len(self.rows)) if self.t(i) <= t_s + 1e-9)
        row = dict(zip(self.names, self.rows[k], strict=True))
        row["t"] = self.t(k)
        return row

    def event_times(self) -> list[float]:
        """[s] of the recorded events (at the row of their loop sequence number) and of the
        supervisor's transitions (their loop clock, less the recorder's t0_s shift)."""
        start, shift = self.meta["start_seq"], float(self.meta.get("t0_s") or 0.0)
        out = [self.t(ev["seq"] - start) for ev in self.meta.get("events", []) if "seq" in ev]
        out += [tr["t"] - shift - self.t0 for tr in self.meta.get("transitions", [])]
        return sorted(out)


@pytest.fixture(scope="module")
def runs(server: Server, api: httpx.Client) -> list[RunFile]:
    r = api.post("/api/lease", json={"name": "replay recorder"})
    assert r.status_code == 200, r.text
    auth = {"Authorization": f"Bearer {r.json()['token']}"}
    phase("recording")
    ids = [_record(api, auth, 3.0, 0.3, changes=True), _record(api, auth, 2.0, -0.2, changes=False)]
    phase("recorded")
    assert api.delete("/api/lease", headers=auth).status_code == 200
    return [RunFile(server.data_dir, i) for i in ids]


# --- the tabs -----------------------------------------------------------------------------
class Tab:
    """One console tab in its own browser context; page errors and console errors kept."""

    def __init__(self, browser: Browser, url: str, *, view_3d: bool, lecturer: bool) -> None:
        self.context = browser.new_context(viewport=VIEWPORT)
        if not view_3d:
            self.context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
        if lecturer:
            self.context.add_init_script(
                f"sessionStorage.setItem('flexlab.lecturer.token', '{LECTURER_TOKEN}')"
            )
        self.page: Page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        self.page.on("pageerror", lambda e: self.errors.append(f"page error: {e}"))
        # The 3D view capped at 5 frames/s: software WebGL beside the loop on 2 cores.
        self.page.goto(f"{url}/?fps={E2E_CHART_FPS}&view_fps=5")
        self.wait("document.body.dataset.ready === '1'", timeout=60_000)
        phase("tab loaded")

    def js(self, expression: str) -> Any:
        return self.page.evaluate(expression)

    def wait(self, expression: str, timeout: float = 20_000) -> None:
        self.page.wait_for_function(expression, polling=100, timeout=timeout)

    def replay(self) -> dict[str, Any]:
        return dict(self.js("flexlab.replay()"))

    def scrub(self, t_s: float) -> None:
        """Drag the scrubber to t_s (the range input's value and its input event)."""
        self.page.locator("#replay-scrub").evaluate(
            "(el, t) => { el.value = String(t); el.dispatchEvent(new Event('input')); }", t_s
        )


@pytest.fixture(scope="module")
def student(browser: Browser, server: Server, runs: list[RunFile]) -> Iterator[Tab]:
    tab = Tab(browser, server.url, view_3d=True, lecturer=False)
    yield tab
    tab.context.close()


@pytest.fixture(scope="module")
def lecturer(browser: Browser, server: Server, student: Tab) -> Iterator[Tab]:
    tab = Tab(browser, server.url, view_3d=False, lecturer=True)
    yield tab
    tab.context.close()


def view_of(api: httpx.Client, tab: Tab) -> dict[str, Any]:
    """What the server's 3D scene draws for this tab (its view tag), or {} if not connected."""
    r = api.get(f"/api/viz/views/{tab.replay()['tag']}")
    return r.json() if r.status_code == 200 else {}


def tip_of(api: httpx.Client, row: dict[str, float], exaggeration: float) -> tuple[float, float]:
    """The tip [m] in the plane from the CSV row: the hub angle turns the arm (hub radius plus
    beam length) and the tip deflection (exaggerated as drawn) lies across it."""
    p = api.get("/api/viz/model").json()["params"]
    arm = p["hub_radius"] + p["beam_length"]
    th, w = row["hub_angle"], row["tip_deflection"] * exaggeration
    return math.cos(th) * arm - math.sin(th) * w, math.sin(th) * arm + math.cos(th) * w


def press(tab: Tab, selector: str) -> None:
    """Click a visible, enabled control (the click event itself: Playwright's wait for a
    "stable" element takes seconds on a page drawing software WebGL on a loaded machine)."""
    button = tab.page.locator(selector)
    expect(button).to_be_visible()
    expect(button).to_be_enabled()
    button.dispatch_event("click")


def pause(tab: Tab) -> None:
    """Press Pause if it plays, in one step in the page (Play/Pause is one toggle: pressed
    from here just after a replay reached its end, it would play it again from the start)."""
    expect(tab.page.locator("#replay-play")).to_be_enabled()
    tab.js("flexlab.replay().playing && document.querySelector('#replay-play').click()")
    assert not tab.replay()["playing"]


def phase(name: str) -> None:
    """A timeline on stdout (shown for a failed test): where a slow machine spends its time."""
    print(f"[{time.monotonic() - _T0:7.1f} s] {name}", flush=True)


_T0 = time.monotonic()


def open_replay(tab: Tab, run_id: int) -> None:
    press(tab, f'table.runs tr[data-run-id="{run_id}"] button:has-text("Replay")')
    tab.wait(f"flexlab.replay().active && flexlab.replay().run_id === {run_id}")


# --- the tests ----------------------------------------------------------------------------
def test_scrubbed_time_shows_the_recorded_tip_in_3d_and_charts(
    student: Tab, api: httpx.Client, runs: list[RunFile]
) -> None:
    run = runs[0]
    rid = run.meta["id"]
    page = student.page
    open_replay(student, rid)
    phase("replay opened")
    expect(page.locator("#replay-label")).to_have_text(f"REPLAY (run {rid})")
    expect(page.locator("#replay-bar")).to_be_visible()
    expect(page.locator("#estop")).to_be_visible()
    expect(page.locator("#estop")).to_be_enabled()
    # Its first window loaded, it plays on its own (from 0, maybe to the end by now); pause
    # it, then scrub.
    student.wait("flexlab.replay().firstFrameMs > 0 && flexlab.replay().loaded_rows > 0")
    pause(student)
    # A time between rows and away from the events: the row shown is the last one before it.
    t_s = 0.4567
    student.scrub(t_s)
    want = run.at(t_s)
    assert want["t"] < t_s  # between rows (a loaded machine may skip cycles: no 1 ms bound)
    # The server's scene for this tab (its own viser client, tagged by the relay).
    phase("scrubbed")
    view = wait_for(
        lambda: (
            (v := view_of(api, student)).get("source") == "replay"
            and abs(v["t"] - want["t"]) < 1e-9
            and not v["pending"]
            and v
        ),
        40,
        "this tab's 3D view drawing the scrubbed row",
    )
    assert view["hub_angle"] == pytest.approx(want["hub_angle"], abs=1e-12)
    tip = tip_of(api, want, view["exaggeration"])
    # The scene computes the tip from the modal coordinates q_i and the mode shapes at the tip;
    # the recorder's tip_deflection is the same sum: 1e-7 m covers two float64 sums' rounding,
    # far below the ~0.1 mm one row's step moves the tip in this run's transient.
    assert abs(view["tip"][0] - tip[0]) < 1e-7 and abs(view["tip"][1] - tip[1]) < 1e-7
    assert abs(want["hub_angle"]) > 0.05  # 0.36 s into a 0.3 rad step: not the rest pose
    # The charts show the same row: the value at the first loaded row at or after its time.
    got = student.js(f"flexlab.valueAt('hub_angle', {want['t']})")
    assert got == want["hub_angle"]
    assert student.replay()["t"] == pytest.approx(t_s, abs=1e-9)
    # Everyone else's scene is untouched: the shared scene draws the live rig (near −0.2 rad,
    # where run 2 left it).
    live = api.get("/api/state").json()["sample"]["hub_angle"]
    assert abs(live - want["hub_angle"]) > 0.05
    assert api.get("/api/viz").json()["hub_angle"] == pytest.approx(live, abs=0.01)
    assert student.errors == []


def _rate(tab: Tab) -> float:
    """Replay seconds per wall second over 0.3 s of the page's clock (read in the page, in
    one call: on a loaded machine each call to the page may take a second)."""
    a, b, playing = tab.page.evaluate(
        """async () => {
          const read = () => [flexlab.replay().t, performance.now()];
          const a = read();
          await new Promise((done) => setTimeout(done, 300));
          return [a, read(), flexlab.replay().playing];
        }"""
    )
    assert playing, "the replay ended while its speed was measured"
    return (b[0] - a[0]) / ((b[1] - a[1]) / 1000.0)


def test_play_pause_speeds_and_event_steps(
    student: Tab, api: httpx.Client, runs: list[RunFile]
) -> None:
    run = runs[0]
    page = student.page
    # Event steps from the start: each lands on the next recorded event (times from the files).
    events = [t for t in run.event_times() if 0.0 < t < run.duration_s]
    assert len(events) >= 2, run.meta  # the gain change and the controller switch at least
    student.scrub(0.0)
    for want in events:
        press(student, "#replay-next")
        student.wait(f"Math.abs(flexlab.replay().t - {want}) < 1e-6")
    expect(page.locator("#replay-event")).to_contain_text("controller")
    press(student, "#replay-prev")
    student.wait(f"Math.abs(flexlab.replay().t - {events[-2]}) < 1e-6")
    expect(page.locator("#replay-event")).to_contain_text("gains kp=4")
    # Speeds while playing, each from the start: the page's clock advances at the speed
    # chosen (2 % for the timer's resolution over 0.3 s), and this tab's 3D clock on the
    # server runs at it too.
    for label, speed in (("0.25×", 0.25), ("1×", 1.0)):
        pause(student)
        student.scrub(0.0)
        press(student, f'#replay-speeds button:has-text("{label}")')
        press(student, "#replay-play")
        student.wait(f"flexlab.replay().speed === {speed} && flexlab.replay().playing")
        assert _rate(student) == pytest.approx(speed, rel=0.02)
        clock = wait_for(lambda s=speed: (c := view_of(api, student).get("clock")) and
                      c["speed"] == s and c, 10, "the 3D clock's speed")  # fmt: skip
        assert clock["playing"] is True
    # Pause: the time stands still while frames go on being drawn.
    pause(student)
    held = student.replay()["t"]
    frames = student.js("flexlab.stats.chartFrames")
    student.wait(f"flexlab.stats.chartFrames > {frames} + 3")
    assert student.replay()["t"] == held
    # 4× to the end: it stops there, at the run's last row.
    press(student, '#replay-speeds button:has-text("4×")')
    press(student, "#replay-play")
    student.wait("flexlab.replay().playing")
    student.wait("!flexlab.replay().playing", timeout=20_000)
    assert student.replay()["t"] == pytest.approx(run.duration_s, abs=1e-9)
    assert student.errors == []


def test_lecturer_shows_a_replay_to_everyone(
    student: Tab, lecturer: Tab, api: httpx.Client, runs: list[RunFile]
) -> None:
    run = runs[1]
    rid = run.meta["id"]
    share = lecturer.page.locator("#replay-share")
    open_replay(lecturer, rid)
    expect(share).to_be_visible()
    expect(share).to_have_text("Show to everyone")
    expect(student.page.locator("#replay-share")).to_be_hidden()  # a student has no such control
    lecturer.wait("flexlab.replay().firstFrameMs > 0")
    pause(lecturer)  # paused, at a time chosen by the lecturer
    t_s = 0.3141
    lecturer.scrub(t_s)
    press(lecturer, "#replay-share")
    expect(share).to_have_text("End for everyone")
    shared = api.get("/api/replay").json()
    assert (shared["active"], shared["run_id"], shared["playing"]) == (True, rid, False)
    assert shared["t_s"] == pytest.approx(t_s, abs=1e-9)
    # The student's tab (replaying run 1 on its own) follows: charts and label...
    student.wait(f"flexlab.replay().mode === 'shared' && flexlab.replay().run_id === {rid}")
    expect(student.page.locator("#replay-label")).to_have_text(f"REPLAY (run {rid})")
    expect(student.page.locator("#replay-by")).to_have_text("shown by the lecturer")
    want = run.at(t_s)
    student.wait(f"flexlab.valueAt('hub_angle', {want['t']}) === {want['hub_angle']!r}")
    assert student.replay()["t"] == pytest.approx(t_s, abs=0.06)  # follows within 50 ms drift
    # ... and its 3D view: the shared scene, which draws run 2's row at that time.
    wait_for(lambda: view_of(api, student).get("source") == "shared", 20, "shared 3D view")
    viz = wait_for(
        lambda: (v := api.get("/api/viz").json()) and abs(v["t"] - want["t"]) < 1e-9 and v,
        20,
        "the shared scene drawing the lecturer's row",
    )
    assert viz["hub_angle"] == pytest.approx(want["hub_angle"], abs=1e-12)
    # The lecturer plays it at 0.25×: the student's clock follows (it polls once a second).
    press(lecturer, '#replay-speeds button:has-text("0.25×")')
    press(lecturer, "#replay-play")
    student.wait(f"flexlab.replay().speed === 0.25 && flexlab.replay().t > {t_s} + 0.01")
    # The student goes back to live: charts and its 3D view leave the replay; it may rejoin.
    press(student, "#replay-live")
    student.wait("!flexlab.replay().active")
    expect(student.page.locator("#replay-bar")).to_be_hidden()
    expect(student.page.locator("#replay-rejoin")).to_be_visible()
    wait_for(lambda: view_of(api, student).get("source") == "live", 20, "its 3D view live")
    assert api.get("/api/replay").json()["active"] is True  # the others still see it
    press(student, "#replay-rejoin")
    student.wait(f"flexlab.replay().mode === 'shared' && flexlab.replay().run_id === {rid}")
    wait_for(lambda: view_of(api, student).get("source") == "shared", 20, "shared 3D view again")
    # The lecturer ends it: everyone is live again.
    press(lecturer, "#replay-share")
    lecturer.wait("!flexlab.replay().active")
    assert api.get("/api/replay").json()["active"] is False
    student.wait("!flexlab.replay().active", timeout=10_000)
    expect(student.page.locator("#replay-bar")).to_be_hidden()
    assert student.errors == [] and lecturer.errors == []


def test_estop_works_during_a_replay(student: Tab, api: httpx.Client, runs: list[RunFile]) -> None:
    open_replay(student, runs[0].meta["id"])
    expect(student.page.locator("#replay-bar")).to_be_visible()
    assert api.get("/api/state").json()["mode"] == "IDLE"
    press(student, "#estop")
    wait_for(lambda: api.get("/api/state").json()["mode"] == "ESTOP", 10, "ESTOP")
    student.wait("document.body.dataset.mode === 'ESTOP'")
    assert student.replay()["active"]  # the replay goes on; the rig is stopped
    r = api.post("/api/reset", headers=LECTURER)
    assert r.status_code == 200, r.text
    assert student.errors == []
