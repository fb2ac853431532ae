"""Events from two successive states: what a viewer's event log shows.

The rig core compares each state it publishes with the one before (10 Hz, and at once when
the mode column of the samples changes), so a change made by any route (the API, the class
queue's timer, the supervisor) is announced the same way.
"""

from __future__ import annotations

from typing import Any

__all__ = ["state_events"]


def _holder(state: dict[str, Any]) -> str | None:
    lease = state.get("lease")
    return lease.get("holder") if isinstance(lease, dict) else None


def _run_id(state: dict[str, Any]) -> int | None:
    rec = state.get("recording")
    return rec.get("run_id") if isinstance(rec, dict) else None


def state_events(prev: dict[str, Any] | None, cur: dict[str, Any]) -> list[dict[str, Any]]:
    """Events (without ``seq`` and time) that turn ``prev`` into ``cur``; none for the first."""
    if prev is None:
        return []
    out: list[dict[str, Any]] = []
    if prev.get("loop_alive", True) and not cur.get("loop_alive", True):
        out.append({"kind": "loop_down", "reason": cur.get("reason")})
    if prev.get("mode") != cur.get("mode"):
        kind = "fault" if cur.get("mode") == "FAULT" else "mode"
        out.append(
            {"kind": kind, "from": prev.get("mode"), "to": cur.get("mode"),
             "reason": cur.get("reason")}
        )  # fmt: skip
    before, after = _run_id(prev), _run_id(cur)
    if before != after:
        if before is not None:
            out.append({"kind": "run_ended", "run_id": before})
        if after is not None:
            out.append({"kind": "run_started", "run_id": after})
    if prev.get("controller") != cur.get("controller"):
        out.append({"kind": "controller", "controller": cur.get("controller")})
    if prev.get("reference") != cur.get("reference"):
        out.append({"kind": "reference", "reference": cur.get("reference")})
    if _holder(prev) != _holder(cur):
        out.append({"kind": "lease", "holder": _holder(cur)})
    return out
