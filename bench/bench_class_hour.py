"""A class of 30 scripted students and a lecturer share one real rig (issue 16's "done when").

One real server (``flexlab serve``'s app on loopback, loop in its own process, SQLite in the
data directory) with compressed slots. 30 students join in order, each in its own thread with
its own HTTP client, as a browser tab would: it long-polls ``GET /api/queue`` with its token,
confirms when offered, resets and starts a recorded run, heartbeats while it holds the rig
and waits for its slot to end. The lecturer's script, meanwhile:

- moves the last student to the head of the line once everyone has joined;
- kills the server (SIGKILL, no shutdown) while the 10th slot (of 30) runs, then starts it
  again on the same data directory; the student whose slot the crash cut joins again at the back;
- preempts the 20th slot, holds the rig for a moment, and releases it (that student keeps the
  head of the line and is offered the rig again).

Afterwards it checks, against what the queue promised (the join order, the lecturer's move,
the rejoin at the back, the preempted student's second offer): the sessions log accounts for
every slot in that order with how each ended, every confirmed slot holds the run its student
started (and the run carries its operator), the rig was never RUNNING and never had torque
on when a student was offered it, the handover gap was kept, and nothing the server had
before the crash was lost. It prints a table of the figures and exits 1 if a check fails.

    .venv/bin/python bench/bench_class_hour.py [--students 30] [--slot-s 6]
"""

from __future__ import annotations

import argparse
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from devkit.live_server import LECTURER_TOKEN, LiveServer, start_server  # noqa: E402

LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
RUN_S = 2.0  # [s] each student's recorded run (inside the slot, so it ends "complete")
PREEMPT_HOLD_S = 1.5  # [s] the lecturer's demo on the rig (part of the scenario, not a wait)


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


class Lab:
    """The server as the clients see it: its URL changes at the restart; ``up`` is clear
    while it is down, so every client waits for it instead of spinning on refused sockets."""

    def __init__(self, server: LiveServer) -> None:
        self.server = server
        self.up = threading.Event()
        self.up.set()
        self.rejoin: set[str] = set()  # students whose slot the crash cut
        self.lock = threading.Lock()
        self.errors: list[str] = []

    @property
    def url(self) -> str:
        return self.server.url

    def call(self, client: httpx.Client, method: str, path: str, **kw: Any) -> httpx.Response:
        """One request, retried across the server's restart (a refused or cut connection)."""
        while True:
            self.up.wait(120)
            try:
                return client.request(method, self.url + path, **kw)
            except httpx.TransportError:
                if self.up.is_set():  # not the planned restart: give it a moment
                    time.sleep(0.2)

    def error(self, text: str) -> None:
        with self.lock:
            self.errors.append(text)


@dataclass
class Student:
    name: str
    token: str
    offers: list[dict[str, Any]] = field(default_factory=list)  # the rig's state at each offer
    runs: list[int] = field(default_factory=list)
    ran: threading.Event = field(default_factory=threading.Event)  # a run of theirs started
    done: threading.Event = field(default_factory=threading.Event)


class Heartbeat(threading.Thread):
    def __init__(self, lab: Lab, token: str, every_s: float) -> None:
        super().__init__(daemon=True)
        self.lab, self.token, self.every_s = lab, token, every_s
        self.stop = threading.Event()
        self.start()

    def run(self) -> None:
        with httpx.Client(timeout=10.0) as client:
            while not self.stop.wait(self.every_s):
                self.lab.call(client, "POST", "/api/lease/heartbeat", headers=bearer(self.token))


def student_main(lab: Lab, s: Student, ttl_s: float, slot_s: float) -> None:
    """A student's browser tab, scripted."""
    client = httpx.Client(timeout=30.0)
    beat: Heartbeat | None = None
    version, held, ran_in_slot = None, False, False
    while True:
        params = {"since": version, "wait_s": 5} if version is not None else {}
        r = lab.call(client, "GET", "/api/queue", params=params, headers=bearer(s.token))
        if r.status_code != 200:
            lab.error(f"{s.name}: GET /api/queue {r.status_code} {r.text[:200]}")
            time.sleep(0.5)
            continue
        snap = r.json()
        version = snap["version"]
        you = snap["you"] or {}
        if you.get("role") == "operator" and you["phase"] == "offered":
            state = lab.call(client, "GET", "/api/state").json()
            s.offers.append({"at": snap["now"], "mode": state["mode"], "reason": state["reason"],
                             "torque": state["sample"].get("torque") if state["sample"] else None,
                             "recording": state["recording"].get("run_id")})  # fmt: skip
            c = lab.call(client, "POST", "/api/queue/confirm", headers=bearer(s.token))
            if c.status_code != 200:
                lab.error(f"{s.name}: confirm {c.status_code} {c.text[:200]}")
            held, ran_in_slot = True, False
            beat = beat or Heartbeat(lab, s.token, ttl_s / 6)
        elif you.get("role") == "operator" and you["phase"] == "active":
            held = True
            if not ran_in_slot:
                ran_in_slot = True
                lab.call(client, "POST", "/api/reset", headers=bearer(s.token))
                run = lab.call(client, "POST", "/api/run", headers=bearer(s.token),
                               json={"duration_s": RUN_S})  # fmt: skip
                if run.status_code == 200:
                    s.runs.append(int(run.json()["run_id"]))
                    s.ran.set()
                else:
                    lab.error(f"{s.name}: POST /api/run {run.status_code} {run.text[:200]}")
            holder = snap["holder"] or {}
            alone = not snap["waiting"] and not snap["handover"]
            if alone and holder.get("since", snap["now"]) <= snap["now"] - slot_s:
                # Nobody waits, so the slot would be renewed for ever: the last one leaves.
                lab.call(client, "DELETE", "/api/queue", headers=bearer(s.token))
        else:
            if held:  # the slot is over (expired, preempted or cut by the crash)
                held = False
                if beat is not None:
                    beat.stop.set()
                    beat = None
            if you.get("role") == "waiting":
                continue
            with lab.lock:
                again = s.name in lab.rejoin
                lab.rejoin.discard(s.name)
            if again:
                j = lab.call(client, "POST", "/api/queue", json={"name": s.name})
                if j.status_code != 200:
                    lab.error(f"{s.name}: rejoin {j.status_code} {j.text[:200]}")
                    break
                s.token = j.json()["token"]
                continue
            if s.runs:
                break
    client.close()
    s.done.set()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--students", type=int, default=30)
    ap.add_argument("--slot-s", type=float, default=6.0)
    args = ap.parse_args()
    # The crash cuts the slot a third of the way through the class, the preempt two thirds.
    crash_at, preempt_at = max(2, args.students // 3), max(3, 2 * args.students // 3)
    n, slot_s, handover_s, ttl_s = args.students, args.slot_s, 1.0, 8.0
    settings = {"slot_s": str(slot_s), "confirm_s": "20", "handover_s": str(handover_s),
                "lease_ttl_s": str(ttl_s), "rejoin_block_s": "3", "viser": "false",
                "simulate_prewarm": "false"}  # fmt: skip
    data = Path(tempfile.mkdtemp(prefix="flexlab-class-hour-")) / "data"
    t_wall = time.monotonic()
    lab = Lab(start_server(data, **settings))
    lect = httpx.Client(timeout=60.0)
    students: list[Student] = []
    for i in range(1, n + 1):
        r = lab.call(lect, "POST", "/api/queue", json={"name": f"s{i:02d}"})
        assert r.status_code == 200, r.text
        j = r.json()
        students.append(Student(j["name"], j["token"]))
    by_name = {s.name: s for s in students}
    # The lecturer moves the last to the head (s01 already holds its offer).
    last = students[-1].name
    lab.call(lect, "POST", "/api/queue/move", json={"name": last, "position": 1}, headers=LECT)
    promised = [students[0].name, last] + [s.name for s in students[1:-1]]
    # The ETAs the class is shown once the move is made (against the offers they got).
    shown = lab.call(lect, "GET", "/api/queue").json()
    etas = {w["name"]: (shown["now"], w["eta_s"], w["position"]) for w in shown["waiting"]}
    threads = [threading.Thread(target=student_main, args=(lab, s, ttl_s, slot_s), daemon=True)
               for s in students]  # fmt: skip
    for t in threads:
        t.start()

    # The crash: during the crash_at-th student slot, once its run is recording.
    crashed = promised[crash_at - 1]
    if not by_name[crashed].ran.wait(600):
        raise TimeoutError(f"{crashed} never started a run")
    before_sessions = lab.call(lect, "GET", "/api/sessions", headers=LECT).json()
    before_runs = lab.call(lect, "GET", "/api/runs").json()
    with lab.lock:
        lab.rejoin.add(crashed)
    lab.up.clear()
    lab.server.proc.send_signal(signal.SIGKILL)
    lab.server.proc.wait(30)
    t_down = time.monotonic()
    lab.server = start_server(data, **settings)
    restart_s = time.monotonic() - t_down
    lab.up.set()
    after_sessions = lab.call(lect, "GET", "/api/sessions", headers=LECT).json()
    after_runs = lab.call(lect, "GET", "/api/runs").json()
    promised = [p for p in promised if p != crashed] + [crashed]

    # The preempt: the preempt_at-th slot of the (new) order, once its run is recording.
    preempted = promised[preempt_at - 1]
    if not by_name[preempted].ran.wait(600):
        raise TimeoutError(f"{preempted} never started a run")
    r = lab.call(lect, "POST", "/api/lease/preempt", headers=LECT)
    assert r.status_code == 200, r.text
    time.sleep(PREEMPT_HOLD_S)
    r = lab.call(lect, "POST", "/api/lease/release", headers=LECT)
    assert r.status_code == 200, r.text

    for s in students:
        if not s.done.wait(60 + n * (slot_s + handover_s + 10)):
            lab.error(f"{s.name} never finished")
    sessions = lab.call(lect, "GET", "/api/sessions", headers=LECT).json()
    runs = {r["id"]: r for r in lab.call(lect, "GET", "/api/runs").json()}
    wall_s = time.monotonic() - t_wall
    code = lab.server.stop()
    lect.close()
    shutil.rmtree(data.parent, ignore_errors=True)
    return report(lab, students, promised, crashed, preempted, sessions, runs, before_sessions,
                  after_sessions, before_runs, after_runs, restart_s, wall_s, code,
                  slot_s, handover_s, crash_at, etas)  # fmt: skip


def report(lab: Lab, students: list[Student], promised: list[str], crashed: str,
           preempted: str, sessions: list[dict], runs: dict[int, dict],
           before_sessions: list[dict], after_sessions: list[dict], before_runs: list[dict],
           after_runs: list[dict], restart_s: float, wall_s: float, stop_code: int,
           slot_s: float, handover_s: float, crash_at: int,
           etas: dict[str, tuple[float, float, int]]) -> int:  # fmt: skip
    checks: list[tuple[str, bool, str]] = []

    def check(what: str, ok: bool, detail: str = "") -> None:
        checks.append((what, bool(ok), detail))

    student_sessions = [s for s in sessions if s["role"] == "student"]
    order = [s["name"] for s in student_sessions]
    expected = list(promised)
    k = expected.index(preempted)
    expected.insert(k + 1, preempted)  # offered again at the head after the release
    expected.insert(crash_at - 1, crashed)  # the cut slot, where it was served first
    check("sessions in the promised order", order == expected, f"{order} vs {expected}")
    ends = {}
    for s in student_sessions:
        ends.setdefault(s["name"], []).append(s["ended"])
    full = [name for name, e in ends.items() if e[-1] in ("expired", "left")]
    check("every student had a full slot", len(full) == len(students), f"{len(full)}")
    check("the crash's slot ended interrupted", ends.get(crashed, [None])[0] == "interrupted",
          str(ends.get(crashed)))  # fmt: skip
    check("the preempted slot ended preempted", ends.get(preempted, [None])[0] == "preempted",
          str(ends.get(preempted)))  # fmt: skip
    lecturer = [s for s in sessions if s["role"] == "lecturer"]
    check(
        "the lecturer's slot is logged as released",
        [s["ended"] for s in lecturer] == ["released"],
        str([s["ended"] for s in lecturer]),
    )
    # Every confirmed slot holds its student's run, and the run names its operator.
    slot_runs = [(s["name"], r["id"]) for s in student_sessions for r in s["runs"]]
    started = sorted((s.name, rid) for s in students for rid in s.runs)
    check("every run started is filed under its slot", sorted(slot_runs) == started,
          f"{len(slot_runs)} filed, {len(started)} started")  # fmt: skip
    wrong_op = [rid for name, rid in slot_runs if runs.get(rid, {}).get("operator") != name]
    check("every run carries its operator", not wrong_op, str(wrong_op))
    statuses = [runs[rid]["status"] for name, rid in slot_runs
                if name not in (crashed, preempted) and rid in runs]  # fmt: skip
    check("every uncut run completed", statuses.count("complete") == len(statuses),
          str(sorted(set(statuses))))  # fmt: skip
    offers = [o for s in students for o in s.offers]
    unsafe = [o for o in offers if o["mode"] == "RUNNING" or o["recording"]
              or (o["torque"] not in (None, 0.0))]  # fmt: skip
    check("no offer found the rig running or with torque on", not unsafe, str(unsafe[:3]))
    gaps = [
        b["offered_at"] - a["to"]
        for a, b in zip(sessions[:-1], sessions[1:], strict=True)
        if a["to"] is not None and a["ended"] in ("expired", "left", "released")
    ]
    check("the handover gap was kept", bool(gaps) and min(gaps) >= handover_s - 1e-6,
          f"min {min(gaps):.3f} s" if gaps else "no gaps")  # fmt: skip
    # Nothing the server had before the crash was lost.
    after_ids = {s["id"]: s for s in after_sessions}
    lost = [s["id"] for s in before_sessions if s["id"] not in after_ids]
    changed = [s["id"] for s in before_sessions if s["id"] in after_ids
               and s["to"] is not None and after_ids[s["id"]] != s]  # fmt: skip
    check("the restart kept every session", not lost and not changed, f"{lost} {changed}")
    kept_runs = {r["id"] for r in after_runs}
    check("the restart kept every run", {r["id"] for r in before_runs} <= kept_runs, "")
    check("no client error", not lab.errors, "; ".join(lab.errors[:5]))
    check("the server stopped cleanly", stop_code == 0, str(stop_code))

    # Figures: the ETA shown after the move against the wait each student then really had
    # (to the first offer), for those offered before the crash and the preempt changed it.
    late, per_place = [], []
    for x in student_sessions[: crash_at - 1]:
        if x["name"] in etas:
            at, eta, pos = etas[x["name"]]
            late.append(x["offered_at"] - at - eta)
            per_place.append(late[-1] / pos)
    slots = [x["to"] - x["from"] for x in student_sessions
             if x["ended"] == "expired" and x["from"] is not None]  # fmt: skip
    print(f"students {len(students)}, slot {slot_s:g} s, handover {handover_s:g} s; "
          f"{len(sessions)} sessions logged; wall time {wall_s:.0f} s; "
          f"restart after SIGKILL {restart_s:.1f} s")  # fmt: skip
    print(f"expired slots: {len(slots)}, length min {min(slots):.2f} / max {max(slots):.2f} s")
    print(f"handover gap: min {min(gaps):.2f} / max {max(gaps):.2f} s")
    if late:
        print(
            f"offer later than the ETA shown (the {len(late)} offered before the crash): "
            f"{min(late):+.2f} to {max(late):+.2f} s, {min(per_place):+.2f} to "
            f"{max(per_place):+.2f} s per place ahead"
        )
    print("| check | result | detail |\n|---|---|---|")
    for what, ok, detail in checks:
        print(f"| {what} | {'ok' if ok else 'FAILED'} | {detail[:160]} |")
    return 0 if all(ok for _, ok, _ in checks) else 1


if __name__ == "__main__":
    sys.exit(main())
