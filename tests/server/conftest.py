"""Fixtures for the server tests (see ``server_harness``): clients of the session's one real
server (``live``, in tests/conftest.py), and the fixed-seed fuzz run started beside them."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer

FUZZ_TEST = "test_fuzz_all_phases"


@pytest.fixture(scope="session", autouse=True)
def _fuzz_beside_the_server_tests(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Any]:
    """As the first server test starts, start the fixed-seed fuzz run in the background
    (test_schemathesis.BackgroundFuzz), if its test is selected: it then runs beside these
    tests instead of in front of its own."""
    if not any(item.name == FUZZ_TEST for item in request.session.items):
        yield None
        return
    from test_schemathesis import BackgroundFuzz

    fuzz = BackgroundFuzz(tmp_path_factory.mktemp("fuzz-background"))
    yield fuzz
    fuzz.close()  # stops its server if the test did not (a run cut short)


@pytest.fixture
def background_fuzz(_fuzz_beside_the_server_tests: Any) -> Any:
    assert _fuzz_beside_the_server_tests is not None, f"{FUZZ_TEST} was not collected"
    return _fuzz_beside_the_server_tests


@pytest.fixture
def http(live: LiveServer) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=live.url, timeout=10.0) as client:
        yield client


@pytest.fixture
def operator(live: LiveServer, http: httpx.Client) -> Iterator[httpx.Client]:
    """A client holding the operator lease (released afterwards; e-stops reset)."""
    http.delete("/api/lease", headers={"Authorization": f"Bearer {LECTURER_TOKEN}"})
    r = http.post("/api/lease", json={"name": "test operator"})
    if r.status_code == 409:  # a revoked lease is handed over through the class queue:
        token = LECTURER_TOKEN  # the lecturer may operate at any time
    else:
        assert r.status_code == 200, r.text
        token = r.json()["token"]
    with httpx.Client(
        base_url=live.url, timeout=10.0, headers={"Authorization": f"Bearer {token}"}
    ) as client:
        client.post("/api/stop")
        client.post("/api/reset")
        yield client
        client.post("/api/stop")
        client.post("/api/reset")
        client.delete("/api/lease")
