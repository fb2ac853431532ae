"""The sessions log as the API shows it: JSON rows and the lecturer's CSV export of a day."""

from __future__ import annotations

import csv
import datetime as dt
import io
from collections.abc import Iterable

from .store import SessionRecord

__all__ = ["day_bounds", "sessions_csv", "spreadsheet_safe", "CSV_COLUMNS"]

#: A cell starting with one of these is a formula (or becomes one) in a spreadsheet (OWASP).
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")

CSV_COLUMNS = (
    "id",
    "name",
    "role",
    "offered_at",
    "from",
    "to",
    "duration_s",
    "confirmed",
    "ended",
    "detail",
    "runs",
)


def day_bounds(day: dt.date) -> tuple[float, float]:
    """[s] epoch times of the server's local midnight starting ``day`` and the next one."""
    start = dt.datetime.combine(day, dt.time()).astimezone()
    end = dt.datetime.combine(day + dt.timedelta(days=1), dt.time()).astimezone()
    return start.timestamp(), end.timestamp()


def _iso(t: float | None) -> str:
    if t is None:
        return ""
    return dt.datetime.fromtimestamp(t).astimezone().isoformat(timespec="seconds")


def spreadsheet_safe(text: str) -> str:
    """A user's text as a CSV cell a spreadsheet shows and never runs: a leading ``=``, ``+``,
    ``-``, ``@``, tab or carriage return is prefixed with ``'`` (OWASP CSV injection)."""
    return "'" + text if text.startswith(_FORMULA_START) else text


def sessions_csv(records: Iterable[SessionRecord]) -> str:
    """One line per slot; times in the server's local time with their UTC offset.

    ``from`` and ``duration_s`` are empty for an offer nobody confirmed (nobody operated);
    every text cell goes through :func:`spreadsheet_safe`."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in records:
        j = r.to_json()
        start = r.started_at
        duration = "" if j["to"] is None or start is None else f"{j['to'] - start:.1f}"
        w.writerow(
            [
                j["id"],
                spreadsheet_safe(j["name"]),
                j["role"],
                _iso(j["offered_at"]),
                _iso(start),
                _iso(j["to"]),
                duration,
                int(j["confirmed"]),
                spreadsheet_safe(j["ended"] or "in progress"),
                spreadsheet_safe(j["detail"] or ""),
                " ".join(str(run["id"]) for run in j["runs"]),
            ]
        )
    return out.getvalue()
