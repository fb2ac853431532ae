"""What travels on the bus: JSON messages, one shape per subject, and their checks.

    samples  {"seq", "first_sample", "decimate", "fields", "samples": [[...], ...]}
             exactly the frame ``WS /api/stream`` sends (SampleSchema's columns in ``fields``);
             ``seq`` counts the frames the rig made, so a jump is a frame lost (on the bus
             while it was down, or by a slow viewer)
    state    {"seq", ...GET /api/state}            at 10 Hz and on every mode change
    events   {"seq", "kind", "wall_time", ...}     runs, faults, mode/controller/queue changes
    scene    {"seq", "t", "theta", "theta_ref", "q": [...], "tip": [x, y]}
             the beam's pose [s, rad, rad, m, m]: a 3D view draws it from the mode shapes
    snapshot reply {"state", "scene", "events", "samples_seq", "schema"}

Subscribers refuse a message that is not one of these shapes (:func:`check`) and count it.
"""

from __future__ import annotations

import json
import math
from typing import Any

__all__ = ["MalformedMessage", "check", "scene_message", "dumps"]


class MalformedMessage(ValueError):
    """A message that is not the shape its subject carries."""


def dumps(message: dict[str, Any]) -> bytes:
    """JSON bytes; non-finite numbers must already be None (``allow_nan=False`` checks)."""
    return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()


def _finite(x: float) -> float:
    return x if math.isfinite(x) else 0.0


def scene_message(
    seq: int, t: float, theta: float, theta_ref: float, q: list[float], w_tip: float, arm_m: float
) -> dict[str, Any]:
    """The pose: hub angle θ, reference θ_ref [rad], modal coordinates q [m] and the tip's
    point (x, y) [m] in the rig's frame, the arm ``arm_m`` from the axis plus the deflection
    perpendicular to it (x = a cos θ − w sin θ, y = a sin θ + w cos θ)."""
    theta, w = _finite(theta), _finite(w_tip)
    c, s = math.cos(theta), math.sin(theta)
    return {
        "seq": seq,
        "t": _finite(t),
        "theta": theta,
        "theta_ref": _finite(theta_ref),
        "q": [_finite(v) for v in q],
        "tip": [arm_m * c - w * s, arm_m * s + w * c],
    }


def _need(cond: bool, why: str) -> None:
    if not cond:
        raise MalformedMessage(why)


def _is_num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _seq(msg: dict[str, Any]) -> None:
    _need(isinstance(msg.get("seq"), int) and msg["seq"] >= 0, "seq must be an integer >= 0")


def check(stream: str, payload: bytes, fields: list[str] | None = None) -> dict[str, Any]:
    """The message decoded, or :class:`MalformedMessage` saying why it is refused.

    ``stream`` is the last token of the subject (``samples``, ``state``, ...); ``fields`` the
    expected sample columns (from the snapshot), checked when given.
    """
    try:
        msg = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MalformedMessage(f"not JSON: {exc}") from None
    _need(isinstance(msg, dict), "not a JSON object")
    if stream == "samples":
        _seq(msg)
        _need(isinstance(msg.get("first_sample"), int), "first_sample must be an integer")
        names = msg.get("fields")
        _need(isinstance(names, list) and all(isinstance(n, str) for n in names), "fields")
        _need(fields is None or names == fields, "fields differ from the rig's schema")
        rows = msg.get("samples")
        _need(isinstance(rows, list) and len(rows) > 0, "samples must be a non-empty list")
        width = len(names)
        for r in rows:
            _need(isinstance(r, list) and len(r) == width, "a row's width is not len(fields)")
            _need(all(v is None or _is_num(v) for v in r), "a row holds a non-number")
    elif stream == "state":
        _seq(msg)
        _need(isinstance(msg.get("mode"), str), "state without a mode")
    elif stream == "events":
        _seq(msg)
        _need(isinstance(msg.get("kind"), str), "event without a kind")
    elif stream == "scene":
        _seq(msg)
        for key in ("t", "theta", "theta_ref"):
            _need(_is_num(msg.get(key)), f"{key} must be a number")
        q, tip = msg.get("q"), msg.get("tip")
        _need(isinstance(q, list) and all(_is_num(v) for v in q), "q must be numbers")
        _need(isinstance(tip, list) and len(tip) == 2 and all(_is_num(v) for v in tip), "tip")
    else:
        raise MalformedMessage(f"unknown stream {stream!r}")
    return msg
