"""The sessions log's CSV never carries a spreadsheet formula from a user's text (OWASP CSV
injection: a cell starting with ``=``, ``+``, ``-``, ``@``, tab or CR gets a leading ``'``),
and an offer nobody confirmed has no ``from`` time or duration (nobody operated). A real
server; names chosen by the people on the lease.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Iterator

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server

from server.classroom.sessions import spreadsheet_safe

LECT = {"Authorization": f"Bearer {LECTURER_TOKEN}"}
FORMULAS = ['=HYPERLINK("http://example.invalid","x")', "+cmd|' /C calc'!A0", "-2+3", "@SUM(1)"]


@pytest.mark.parametrize(
    ("text", "cell"),
    [
        ("=1+1", "'=1+1"),
        ("+1", "'+1"),
        ("-1", "'-1"),
        ("@A1", "'@A1"),
        ("\t=1", "'\t=1"),
        ("\r=1", "'\r=1"),
        ("Ann", "Ann"),
        ("a=b", "a=b"),  # only a leading character makes a formula
        ("", ""),
    ],
)
def test_spreadsheet_safe(text: str, cell: str) -> None:
    assert spreadsheet_safe(text) == cell


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(
        tmp_path_factory.mktemp("csv"),
        viser="false",
        simulate_prewarm="false",
        lease_ttl_s="600",
        handover_s="0",
    )
    yield server
    assert server.stop() == 0, server.tail()


def wait_queue(http: httpx.Client, until: object, timeout: float = 30.0) -> dict:
    """Long-poll the queue until ``until(snapshot)`` holds."""
    deadline = time.monotonic() + timeout
    snap = http.get("/api/queue").json()
    while not until(snap):  # type: ignore[operator]
        assert time.monotonic() < deadline, f"queue never reached the state: {snap}"
        snap = http.get("/api/queue", params={"since": snap["version"], "wait_s": 5}).json()
    return snap


def test_sessions_csv_escapes_formulas_and_leaves_offers_without_a_start(
    srv: LiveServer,
) -> None:
    with httpx.Client(base_url=srv.url, timeout=30) as http:
        for name in FORMULAS:
            r = http.post("/api/lease", json={"name": name})
            assert r.status_code == 200, r.text
            token = r.json()["token"]
            assert http.delete(
                "/api/lease", headers={"Authorization": f"Bearer {token}"}
            ).is_success
            wait_queue(http, lambda q: q["holder"] is None and q["handover"] is None)
        holder = http.post("/api/lease", json={"name": "Holder"}).json()["token"]
        assert http.post("/api/queue", json={"name": "Ann"}).status_code == 200
        http.delete("/api/lease", headers={"Authorization": f"Bearer {holder}"})
        wait_queue(http, lambda q: (q["holder"] or {}).get("name") == "Ann")
        assert http.post("/api/queue/skip", headers=LECT).status_code == 200  # never confirmed
        r = http.get("/api/sessions.csv", headers=LECT)
        assert r.status_code == 200, r.text
    rows = list(csv.DictReader(io.StringIO(r.text)))
    by_name = {row["name"]: row for row in rows}
    for name in FORMULAS:
        assert "'" + name in by_name, (name, list(by_name))
    assert not any(row["name"][:1] in "=+-@" for row in rows)
    ann = by_name["Ann"]
    assert ann["confirmed"] == "0" and ann["ended"] == "skipped"
    assert ann["from"] == "" and ann["duration_s"] == "" and ann["offered_at"] != ""
    op = by_name["'" + FORMULAS[0]]
    assert op["confirmed"] == "1" and op["from"] != "" and float(op["duration_s"]) >= 0
