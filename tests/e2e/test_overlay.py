"""Overlay and compare (issue 17) and the Runs panel's operator column and filter (issue 16),
in a real browser against a real server.

Seven runs are recorded through the API by two lease holders: alice runs two step responses
and bob one, each with its own joint-PD gains and its own step time, then bob records four
short runs (the seventh run is the one a selection of six refuses). In the page: the operator
filter shows exactly the runs GET /api/runs?operator= lists; three runs are compared. Expected
values come from the recorded CSVs, computed here (not by server/run_compare.py): the plotted
series at sampled rows; the tip's rise (10-90 %), settling (2 %), overshoot past the step's
target and RMS tracking error; peak |torque| and |tip deflection|; each run's step time,
bracketed by its reference column; and a long run's min/max per pixel column.
"""

from __future__ import annotations

import io
import math
import re
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from browser_harness import Server, start_server, stop_server

from devkit.live_server import wait_run_closed

pytest.importorskip("playwright.sync_api")
from playwright.sync_api import Browser, Page, expect  # noqa: E402

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]

expect.set_options(timeout=20_000)  # a bound for a loaded 2-core machine, not a wait
VIEWPORT = {"width": 1280, "height": 720}
LIVE_FPS = 5
SIGNALS = ("hub_angle", "tip_angle", "tip_deflection", "torque")
DISPLAY_SCALE = {"tip_deflection": 1e3}  # the chart shows mm; the CSV has m
AMPLITUDE = 0.3  # [rad] every step's size, from offset 0


@dataclass(frozen=True)
class Spec:
    operator: str
    kp: float  # [N m/rad]
    kd: float  # [N m s/rad]
    start: float  # [s] the reference step's time from the run start
    duration: float  # [s]
    home: bool = True  # home first (the compared runs start from rest at θ = 0)


# 1.5 s at 1 kHz is 1500 rows: under the 2000 the overlay takes whole (PX_MIN = 1000 pixel
# columns), so the page plots the rows themselves and they can be compared row by row.
COMPARED = (
    Spec("alice", 1.5, 0.6, 0.10, 1.5),
    Spec("alice", 3.0, 0.8, 0.30, 1.5),
    Spec("bob", 5.0, 1.0, 0.50, 1.5),
)
# Short runs that only make up the seventh; no homing between them (time is short).
FILLERS = tuple(Spec("bob", 2.0, 0.7, 0.05, 0.1, home=False) for _ in range(4))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    # One long slot per holder and no handover gap: alice hands the rig to bob at once. The
    # holders here are scripted clients that send no heartbeat: a lease lasting the module
    # (a 10 s one would end alice's slot, and stop her run, on a loaded machine).
    s = start_server(
        tmp_path_factory.mktemp("overlay"), slot_s="7200", handover_s="0", lease_ttl_s="600"
    )
    phase("server healthy")
    yield s
    code = stop_server(s)
    assert code == 0, s.tail()


@pytest.fixture(scope="module")
def api(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=20.0) as client:
        yield client


_T0 = time.monotonic()


def phase(name: str) -> None:
    """A timeline on stdout (shown for a failed test): where a slow machine spends its time."""
    print(f"[{time.monotonic() - _T0:6.1f} s] {name}", flush=True)


def claim(api: httpx.Client, name: str, timeout: float = 30.0) -> dict[str, str]:
    """The lease for ``name`` (polled: after a release the rig is homed before it is free)."""
    deadline = time.monotonic() + timeout
    while True:
        r = api.post("/api/lease", json={"name": name})
        if r.status_code == 200:
            return {"Authorization": f"Bearer {r.json()['token']}"}
        assert r.status_code == 409, r.text
        assert time.monotonic() < deadline, f"{name} never got the rig: {r.text}"
        time.sleep(0.05)  # polling interval, bounded by the deadline


def record(api: httpx.Client, auth: dict[str, str], spec: Spec) -> int:
    """One recorded step run with ``spec``'s gains and step; returns its id once closed."""
    r = api.put(
        "/api/controller", json={"name": "joint_pd", "gains": {"kp": spec.kp, "kd": spec.kd}},
        headers=auth,
    )  # fmt: skip
    assert r.status_code == 200, r.text
    ref = {"kind": "step", "amplitude": AMPLITUDE, "offset": 0.0, "start": spec.start}
    r = api.put("/api/reference", json=ref, headers=auth)
    assert r.status_code == 200, r.text
    r = api.post("/api/run", json={"duration_s": spec.duration, "home": spec.home}, headers=auth)
    assert r.status_code == 200, r.text
    run_id = int(r.json()["run_id"])
    meta = wait_run_closed(api, run_id, timeout=30.0)
    assert meta["status"] == "complete", meta
    return run_id


def read_csv(api: httpx.Client, run_id: int) -> dict[str, np.ndarray]:
    text = api.get(f"/api/runs/{run_id}/data.csv").text
    header = text.split("\n", 1)[0].split(",")
    names = [h.split(" [")[0].strip() for h in header]
    rows = np.loadtxt(io.StringIO(text), delimiter=",", skiprows=1, ndmin=2)
    return {n: rows[:, k] for k, n in enumerate(names)}


@dataclass
class Recorded:
    ids: list[int]  # the three compared, in recording order
    all_ids: list[int]
    csv: dict[int, dict[str, np.ndarray]]
    specs: dict[int, Spec]


@pytest.fixture(scope="module")
def opened(browser: Browser, server: Server) -> Iterator[Page]:
    """The console, loading while the runs are recorded (its load is most of a page's cost)."""
    context = browser.new_context(viewport=VIEWPORT)
    # No 3D view: this test is about the Runs panel and the overlay (and the machine is small).
    context.add_init_script("localStorage.setItem('flexlab.view3d', 'off')")
    p = context.new_page()
    errors: list[str] = []
    p.on("pageerror", lambda e: errors.append(str(e)))
    # The live strip charts are not under test: drawn at 5 frames/s they leave the page's
    # main thread (and the machine's 2 cores) to the Runs panel and the overlay.
    p.goto(f"{server.url}/?fps={LIVE_FPS}", wait_until="commit")
    yield p
    context.close()
    assert errors == [], errors


@pytest.fixture(scope="module")
def recorded(api: httpx.Client, opened: Page) -> Recorded:
    ids: list[int] = []
    all_ids: list[int] = []
    specs: dict[int, Spec] = {}
    holder, auth = "", {}
    for k, spec in enumerate(COMPARED + FILLERS):
        if spec.operator != holder:
            if auth:
                assert api.delete("/api/lease", headers=auth).status_code == 200
            holder, auth = spec.operator, claim(api, spec.operator)
        run_id = record(api, auth, spec)
        phase(f"run {run_id} recorded ({spec.operator}, kp={spec.kp:g})")
        all_ids.append(run_id)
        specs[run_id] = spec
        if k < len(COMPARED):
            ids.append(run_id)
    api.delete("/api/lease", headers=auth)
    return Recorded(ids, all_ids, {i: read_csv(api, i) for i in ids}, specs)


@pytest.fixture(scope="module")
def page(opened: Page, recorded: Recorded) -> Page:
    """The console ready, listing every run recorded (Refresh: a run as short as the fillers
    may end between two of the page's state polls)."""
    opened.wait_for_function("document.body.dataset.ready === '1'", polling=100, timeout=60_000)
    phase("page ready")
    opened.click("#runs-refresh")
    n = len(recorded.all_ids)
    opened.wait_for_function(
        f"document.querySelectorAll('#runs-body tr').length === {n}", polling=100
    )
    return opened


def visible_run_ids(page: Page) -> list[int]:
    return page.evaluate(
        "[...document.querySelectorAll('#runs-body tr')].filter((tr) => !tr.hidden)"
        ".map((tr) => Number(tr.dataset.runId))"
    )


def tick(page: Page, run_id: int) -> None:
    page.locator(f"#runs-body tr[data-run-id='{run_id}'] input.run-pick").check()


def test_the_runs_panel_shows_and_filters_by_operator(
    page: Page, api: httpx.Client, recorded: Recorded, screenshots: Path
) -> None:
    shown = page.evaluate(
        "Object.fromEntries([...document.querySelectorAll('#runs-body tr')]"
        ".map((tr) => [tr.dataset.runId, tr.querySelector('td.operator').textContent]))"
    )
    assert shown == {str(i): s.operator for i, s in recorded.specs.items()}
    for name in ("alice", "bob"):
        page.select_option("#runs-operator", name)
        phase(f"filter {name} chosen")
        expected = sorted(r["id"] for r in api.get("/api/runs", params={"operator": name}).json())
        assert expected == sorted(i for i, s in recorded.specs.items() if s.operator == name)
        assert sorted(visible_run_ids(page)) == expected
        expect(page.locator("#runs-status")).to_contain_text(f"{len(expected)} of")
    page.select_option("#runs-operator", "")
    phase("filtered by operator")
    # The Runs table at 1280x720 with its operator column: nothing scrolls sideways or is cut.
    wide = page.evaluate(
        "(() => { const w = document.querySelector('#runs-card .table-wrap');"
        " return [w.scrollWidth - w.clientWidth, document.documentElement.scrollWidth]; })()"
    )
    assert wide[0] <= 1 and wide[1] <= VIEWPORT["width"], wide
    cut = [e for e in page.evaluate(CUT, ".runs-tools > *, #runs-body td.operator") if e["cut"]]
    assert cut == [], cut
    page.locator("#runs-card").screenshot(path=str(screenshots / "runs-operator-1280x720.png"))
    assert sorted(visible_run_ids(page)) == sorted(r["id"] for r in api.get("/api/runs").json())


def test_a_seventh_run_is_refused_with_its_reason(page: Page, recorded: Recorded) -> None:
    first, seventh = recorded.all_ids[:6], recorded.all_ids[6]
    for run_id in first:
        tick(page, run_id)
    expect(page.locator("#runs-compare")).to_be_enabled()
    expect(page.locator("#runs-compare")).to_have_text("Compare 6")
    box = page.locator(f"#runs-body tr[data-run-id='{seventh}'] input.run-pick")
    box.click()
    expect(box).not_to_be_checked()
    reason = page.locator("#runs-compare-reason")
    expect(reason).to_be_visible()
    expect(reason).to_contain_text("at most 6")
    expect(page.locator("#runs-compare")).to_have_text("Compare 6")
    phase("a seventh refused")
    page.click("#runs-clear")
    expect(page.locator("#runs-compare")).to_be_disabled()
    assert page.locator("#runs-body input.run-pick:checked").count() == 0


def close_at_4_digits(shown: float, exact: float) -> bool:
    """``shown`` is ``exact`` to 4 significant digits (half a unit of the 4th digit)."""
    if exact == 0.0:
        return shown == 0.0
    half_unit = 0.5 * 10 ** (math.floor(math.log10(abs(exact))) - 3)
    return abs(shown - exact) <= half_unit * (1 + 1e-9)


def crossing(t: np.ndarray, progress: np.ndarray, level: float) -> float:
    """The first time ``progress`` reaches ``level``, linearly interpolated between rows
    (inf when it never does)."""
    if not np.any(progress >= level):
        return math.inf
    k = int(np.argmax(progress >= level))
    if k == 0:
        return float(t[0])
    p0, p1 = progress[k - 1], progress[k]
    return float(t[k - 1] + (level - p0) / (p1 - p0) * (t[k] - t[k - 1]))


def expected_metrics(col: dict[str, np.ndarray], spec: Spec) -> dict[str, float | None]:
    """The table's definitions, by hand: RUNNING rows (mode 1), time from the run start; the
    tip's step response after the step (rise 10-90 %, settling into ±2 % from the step time,
    None when the record ends outside the band)."""
    run = col["mode"] == 1
    t = col["t"][run] - col["t"][0]
    tip = col["tip_angle"][run]
    after = t >= spec.start - 1e-12
    ta, ya = t[after] - spec.start, tip[after]
    progress = ya / AMPLITUDE  # 0 at the offset, 1 at the target
    outside = np.flatnonzero(np.abs(ya - AMPLITUDE) > 0.02 * AMPLITUDE)
    settled = outside.size == 0 or outside[-1] < ya.size - 1
    settling = (float(ta[outside[-1] + 1]) if outside.size else float(ta[0])) if settled else None
    rise = crossing(ta, progress, 0.9) - crossing(ta, progress, 0.1)
    return {
        "rise_time_s": rise if math.isfinite(rise) else None,
        "settling_time_s": settling,
        "overshoot_pct": max(0.0, 100.0 * float(np.max(ya - AMPLITUDE)) / AMPLITUDE),
        "peak_tip_deflection_m": float(np.max(np.abs(col["tip_deflection"][run]))),
        "peak_torque_nm": float(np.max(np.abs(col["torque"][run]))),
        "rms_tracking_error_tip_rad": float(np.sqrt(np.mean((col["reference"][run] - tip) ** 2))),
    }


def step_bracket(col: dict[str, np.ndarray]) -> tuple[float, float]:
    """The times [s from the run start] of the last row before the reference's step and of
    the first row after it: the step time lies in (before, after]."""
    k = int(np.argmax(np.abs(col["reference"] - col["reference"][0]) > 0.5 * AMPLITUDE))
    t = col["t"] - col["t"][0]
    return float(t[k - 1]), float(t[k])


# The overlay table's cells: {row key: {run id: text}}.
TABLE_CELLS = """Object.fromEntries(
  [...document.querySelectorAll('#overlay-table tbody tr')].map((tr) => [tr.dataset.key,
    Object.fromEntries([...tr.querySelectorAll('td')].map((td) =>
      [td.dataset.runId, td.textContent.trim()]))]))"""


def snapshot(page: Page) -> dict[str, Any]:
    return page.evaluate("flexlab.overlay()")


def runs_of(snap: dict[str, Any], key: str) -> dict[int, dict[str, Any]]:
    return {s["runId"]: s for s in snap["series"][key] if s["kind"] == "run"}


def test_three_runs_overlaid_and_compared(
    page: Page, recorded: Recorded, screenshots: Path
) -> None:
    ids = recorded.ids
    for run_id in ids:
        tick(page, run_id)
    page.click("#runs-compare")
    page.wait_for_function(
        "document.querySelector('#overlay-card').dataset.state === 'ready'", polling=100
    )
    phase("overlay drawn")
    # Scrolled to, with its head in view and not under the sticky top bar.
    assert page.evaluate(UNCOVERED, HEAD) == [], "the overlay's head is covered"
    page.screenshot(path=str(screenshots / "overlay-compare-1280x720.png"))
    snap = snapshot(page)
    assert snap["ids"] == ids and snap["align"] == "start"
    # Every run came whole from the envelope endpoint (short runs: their rows).
    assert [r["decimated"] for r in snap["runs"]] == [False] * 3

    # Legend: one entry per run naming it, its controller and its gains.
    assert [e["runId"] for e in snap["legend"]] == ids
    for entry, run_id in zip(snap["legend"], ids, strict=True):
        spec = recorded.specs[run_id]
        text = entry["text"]
        assert f"run {run_id}" in text and "joint pd" in text, text
        assert f"kp={spec.kp:g}" in text and f"kd={spec.kd:g}" in text, text
    expect(page.locator("#overlay-legend li[data-run-id]")).to_have_count(3)

    # The plotted series are the CSVs' rows: every 50th row (and the last), exactly, since
    # the page plots the numbers the server parsed from the same CSV text (shortest repr).
    for key in SIGNALS:
        plotted = runs_of(snap, key)
        assert sorted(plotted) == sorted(ids)
        for run_id in ids:
            col = recorded.csv[run_id]
            t = col["t"] - col["t"][0]
            x, y = np.asarray(plotted[run_id]["x"]), np.asarray(plotted[run_id]["y"])
            assert x.shape == t.shape, (key, run_id, x.shape, t.shape)
            rows = np.r_[np.arange(0, t.size, 50), t.size - 1]
            np.testing.assert_allclose(x[rows], t[rows], rtol=0, atol=1e-12)
            want = col[key][rows] * DISPLAY_SCALE.get(key, 1.0)
            np.testing.assert_allclose(y[rows], want, rtol=1e-12, atol=1e-15)

    # The table's figures, as shown, against the metrics computed here from the CSVs.
    cells = page.evaluate(TABLE_CELLS)
    for run_id in ids:
        want = expected_metrics(recorded.csv[run_id], recorded.specs[run_id])
        for key, value in want.items():
            text = cells[key][str(run_id)]
            if value is None:  # never reached 90 %, or not settled by the end of the record
                assert text == ("not settled" if key == "settling_time_s" else "–"), (key, text)
                continue
            scale = 1e3 if key.endswith("_m") else 1.0  # the table shows mm
            why = (run_id, key, text, value, {k: v[str(run_id)] for k, v in cells.items()})
            assert re.fullmatch(r"-?[0-9.e+-]+", text), why
            assert close_at_4_digits(float(text), value * scale), why
        spec = recorded.specs[run_id]
        gains = cells["gains"][str(run_id)]
        assert f"kp={spec.kp:g}" in gains and f"kd={spec.kd:g}" in gains, gains
        assert cells["operator"][str(run_id)] == spec.operator
        assert "sim" in cells["rig"][str(run_id)], cells["rig"]

    # The links: the figure and the zips of exactly these runs.
    q = ",".join(map(str, ids))
    assert (
        page.get_attribute("#overlay-png", "href") == f"/api/runs/compare.png?ids={q}&align=start"
    )
    for fmt in ("csv", "mcap", "mat"):
        href = page.get_attribute(f"#overlay-zip-{fmt}", "href")
        assert href == f"/api/runs/export.zip?ids={q}&format={fmt}"

    # At the reference step: each run moves left by its own step time, which the CSV's
    # reference column brackets between two rows (one period apart, or more where the loop
    # skipped cycles).
    phase("start-aligned series and the table checked")
    page.check("input[name='overlay-align'][value='step']")
    page.wait_for_function("flexlab.overlay().align === 'step'", polling=100)
    stepped = snapshot(page)
    shifts = {r["id"]: r["shift"] for r in stepped["runs"]}
    assert len(set(shifts.values())) == 3  # three different step times
    for key in SIGNALS:
        before, after = runs_of(snap, key), runs_of(stepped, key)
        for run_id in ids:
            before_step, after_step = step_bracket(recorded.csv[run_id])
            assert before_step < shifts[run_id] <= after_step + 1e-9, (run_id, shifts)
            moved = np.asarray(before[run_id]["x"]) - np.asarray(after[run_id]["x"])
            np.testing.assert_allclose(moved, shifts[run_id], rtol=0, atol=1e-9)
            assert before[run_id]["y"] == after[run_id]["y"]
    assert "step" in page.get_attribute("#overlay-png", "href")
    assert_not_clipped(page)
    page.locator("#overlay-card").screenshot(path=str(screenshots / "overlay-1280x720.png"))


# The overlay's head: what must be seen, not covered, once Compare has scrolled to it.
HEAD = ["#overlay-title", "#overlay-close", "input[name='overlay-align'][value='step']"]
# Selectors whose element is not the one found at its own centre (covered, or out of view).
UNCOVERED = """(sels) => sels.filter((sel) => {
  const e = document.querySelector(sel);
  const r = e.getBoundingClientRect();
  const hit = document.elementFromPoint(r.x + r.width / 2, r.y + r.height / 2);
  return !(hit && (hit === e || e.contains(hit)));
})"""
# Text boxes each chart noted while drawing (CanvasPlot.boxes), in canvas pixels.
OVERLAY_PLOTS = """() => flexlab.panels.overlay.charts.map((c) => ({
  id: c.canvas.id, width: c.width, height: c.height, boxes: c.boxes.map((b) => ({ ...b })),
}))"""
# Elements whose content must be whole: box (CSS px) and whether it is cut.
CUT = """(sel) => [...document.querySelectorAll(sel)].map((e) => {
  const r = e.getBoundingClientRect();
  return { text: e.textContent.trim().slice(0, 40), x: r.x, w: r.width, right: r.right,
           cut: e.scrollWidth > e.clientWidth + 1 };
})"""


def assert_not_clipped(page: Page) -> None:
    """At 1280x720: no horizontal page scroll, no chart text off its canvas or over another,
    the controls, legend and table cells whole and inside the card."""
    problems = []
    width = page.evaluate("document.documentElement.scrollWidth")
    if width > VIEWPORT["width"]:
        problems.append(f"page scrolls sideways: {width} px")
    for plot in page.evaluate(OVERLAY_PLOTS):
        boxes = plot["boxes"]
        kinds = {b["what"] for b in boxes}
        if not {"title", "xlabel", "xtick", "ytick", "legend"} <= kinds:
            problems.append(f"{plot['id']}: drew only {sorted(kinds)}")
        for b in boxes:
            if b["x"] < -0.5 or b["y"] < -0.5 or b["x"] + b["w"] > plot["width"] + 0.5:
                problems.append(f"{plot['id']}: {b['text']!r} leaves the canvas")
        for i, a in enumerate(boxes):
            for b in boxes[i + 1 :]:
                if (
                    a["x"] < b["x"] + b["w"] and b["x"] < a["x"] + a["w"]
                    and a["y"] < b["y"] + b["h"] and b["y"] < a["y"] + a["h"]
                ):  # fmt: skip
                    problems.append(f"{plot['id']}: {a['text']!r} overlaps {b['text']!r}")
    card = page.locator("#overlay-card").bounding_box()
    assert card is not None
    sels = (
        "#overlay-card .card-head > *, .overlay-tools label, .overlay-tools a, "
        "#overlay-legend li, #overlay-table th, #overlay-table td, .runs-tools > *"
    )
    for e in page.evaluate(CUT, sels):
        if e["cut"]:
            problems.append(f"cut: {e}")
    for e in page.evaluate(CUT, "#overlay-card *"):
        if e["w"] and e["right"] > card["x"] + card["width"] + 0.5:
            problems.append(f"beyond the card: {e}")
    wrap = page.evaluate(
        "(() => { const w = document.querySelector('.overlay-table-wrap');"
        " return w.scrollWidth - w.clientWidth; })()"
    )
    if wrap > 1:
        problems.append(f"the table scrolls sideways by {wrap} px")
    assert not problems, "\n".join(problems[:20])


# A long run's trace as the overlay draws it: the envelope endpoint at `px` pixel columns,
# turned into x-y points by the page's own envelopeTrace.
ZIGZAG = """async ([id, px]) => {
  const { envelopeTrace } = await import('/js/overlay.js');
  const env = await (await fetch(`/api/runs/${id}/envelope?columns=torque&px=${px}`)).json();
  const { x, y } = envelopeTrace(env, 'torque');
  return { decimated: env.decimated, t: env.t, tEnd: env.t_end,
           x: Array.from(x), y: Array.from(y) };
}"""


def test_a_long_run_is_drawn_from_its_min_max_envelope(page: Page, recorded: Recorded) -> None:
    """More rows than two per pixel column (here 1500 rows in 100 columns, as a 600 s run in
    1000): the page draws each column's min at its first sample time and its max at its last,
    which the CSV's rows in that column give."""
    run_id = recorded.ids[0]
    got = page.evaluate(ZIGZAG, [run_id, 100])
    assert got["decimated"] is True
    col = recorded.csv[run_id]
    t, torque = col["t"] - col["t"][0], col["torque"]
    x, y = np.asarray(got["x"]), np.asarray(got["y"])
    assert x.size == y.size == 2 * len(got["t"]) <= 200
    covered = 0
    for i, (t0, t1) in enumerate(zip(got["t"], got["tEnd"], strict=True)):
        rows = (t >= t0 - 1e-12) & (t <= t1 + 1e-12)
        covered += int(rows.sum())
        assert (x[2 * i], x[2 * i + 1]) == (t0, t1)
        assert (y[2 * i], y[2 * i + 1]) == (torque[rows].min(), torque[rows].max()), i
    assert covered == t.size  # every row falls in one column
