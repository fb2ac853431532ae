"""Fixtures for the server tests (see ``server_harness``): one real server for the session."""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest
from server_harness import LECTURER_TOKEN, LiveServer, start_server


@pytest.fixture(scope="session")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """One server shared by the server tests (viser on, ephemeral ports)."""
    # Leases here must outlive a slow module on a loaded machine (expiry has its own test
    # and server in test_lease_restart.py).
    server = start_server(tmp_path_factory.mktemp("data"), lease_ttl_s="600")
    yield server
    code = server.stop()
    assert code == 0, (server.data_dir / "server.log").read_text(errors="replace")[-3000:]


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
