"""The sessions log as the API shows it: JSON rows and the lecturer's CSV export of a day."""

from __future__ import annotations

import csv
import datetime as dt
import io
from collections.abc import Iterable

from .store import SessionRecord

__all__ = ["day_bounds", "sessions_csv", "CSV_COLUMNS"]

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


def sessions_csv(records: Iterable[SessionRecord]) -> str:
    """One line per slot; times in the server's local time with their UTC offset."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    for r in records:
        j = r.to_json()
        duration = "" if j["to"] is None else f"{j['to'] - j['from']:.1f}"
        w.writerow(
            [
                j["id"],
                j["name"],
                j["role"],
                _iso(j["offered_at"]),
                _iso(j["from"]),
                _iso(j["to"]),
                duration,
                int(j["confirmed"]),
                j["ended"] or "in progress",
                j["detail"] or "",
                " ".join(str(run["id"]) for run in j["runs"]),
            ]
        )
    return out.getvalue()
