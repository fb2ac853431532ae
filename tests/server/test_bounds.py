"""Every path anyone may use without a token is bounded (a real server, real sockets, real
bursts): the queue's length cap and the per-address join rate answer 429 with Retry-After;
a rejoin with your own token still answers; websocket clients that stop reading are
disconnected after ``FLEXLAB_WS_IDLE_S`` and their slots come back (``/api/stream`` and the
3D view's ``/viser``).
"""

from __future__ import annotations

import base64
import os
import socket
import threading
import time
from collections.abc import Iterator

import httpx
import pytest
import viser
from server_harness import LiveServer, start_server, wait_for
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from server.classroom.queue import ClassQueue, QueueConfig
from server.classroom.store import BlockRecord, MemoryStore, QueueSnapshot

QUEUE_MAX, BURST, RATE = 6, 12, 0.5  # 0.5/s: a 1-2 s burst earns at most 1-2 more joins
IDLE_S, STREAM_MAX, VISER_MAX = 2.0, 4, 3


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    server = start_server(
        tmp_path_factory.mktemp("bounds"),
        queue_max=str(QUEUE_MAX),
        join_burst=str(BURST),
        join_rate_per_s=str(RATE),
        ws_idle_s=str(IDLE_S),
        stream_max_clients=str(STREAM_MAX),
        viser_max_clients=str(VISER_MAX),
        lease_ttl_s="600",
        simulate_prewarm="false",
    )
    yield server
    assert server.stop() == 0, server.tail()


def idle_websocket(port: int, path: str, protocol: str | None = None) -> socket.socket:
    """A client that completes the websocket handshake and then never reads a byte."""
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # fills within a few frames
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [
        f"GET {path} HTTP/1.1",
        f"Host: 127.0.0.1:{port}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        f"Sec-WebSocket-Key: {key}",
        "Sec-WebSocket-Version: 13",
    ]
    if protocol:
        lines.append(f"Sec-WebSocket-Protocol: {protocol}")
    s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
    head = b""
    while b"\r\n\r\n" not in head:  # the handshake answer only, byte by byte: no frame read
        chunk = s.recv(1)
        assert chunk, "closed during the handshake"
        head += chunk
    assert head.split(b"\r\n")[0].split()[1] == b"101", head
    return s


def test_queue_cap_answers_429_and_a_rejoin_still_works(srv: LiveServer) -> None:
    with httpx.Client(base_url=srv.url, timeout=10) as http:
        http.post("/api/lease", json={"name": "Holder"})  # the rig is held: everyone waits
        tokens = []
        for i in range(QUEUE_MAX):
            r = http.post("/api/queue", json={"name": f"student {i}"})
            assert r.status_code == 200, r.text
            tokens.append(r.json()["token"])
        r = http.post("/api/queue", json={"name": "one too many"})
        assert r.status_code == 429, r.text
        assert r.json()["code"] == "queue_full"
        assert int(r.headers["Retry-After"]) >= 1
        # The same person asking again keeps their place (no new place is needed).
        again = http.post(
            "/api/queue",
            json={"name": "student 2"},
            headers={"Authorization": f"Bearer {tokens[2]}"},
        )
        assert again.status_code == 200 and again.json()["position"] == 3
        for t in tokens:
            http.request("DELETE", "/api/queue", headers={"Authorization": f"Bearer {t}"})


def test_a_join_burst_from_one_address_is_rate_limited(srv: LiveServer) -> None:
    """40 joins at once from one address: the burst's worth pass the limiter (at most the
    queue's cap of them get a place), the rest get 429 too_many_requests with Retry-After."""
    codes: list[tuple[int, str, str | None]] = []
    lock = threading.Lock()
    go = threading.Event()

    def join(i: int) -> None:
        # From 127.0.0.3: a client address of its own, with a full bucket.
        transport = httpx.HTTPTransport(local_address="127.0.0.3")
        with httpx.Client(base_url=srv.url, timeout=30, transport=transport) as http:
            go.wait(10)
            r = http.post("/api/queue", json={"name": f"burst {i}"})
            with lock:
                codes.append(
                    (r.status_code, r.json().get("code", ""), r.headers.get("Retry-After"))
                )

    threads = [threading.Thread(target=join, args=(i,)) for i in range(40)]
    for t in threads:
        t.start()
    t0 = time.monotonic()
    go.set()
    for t in threads:
        t.join(60)
    elapsed = time.monotonic() - t0
    limited = [c for c in codes if c[1] == "too_many_requests"]
    passed = [c for c in codes if c[1] != "too_many_requests"]
    assert len(codes) == 40
    # The bucket holds BURST; it refills RATE per second while the burst is served.
    assert BURST <= len(passed) <= BURST + int(elapsed * RATE) + 1, (len(passed), elapsed)
    assert all(c[0] == 429 and c[2] is not None and int(c[2]) >= 1 for c in limited)
    assert all(c[0] in (200, 429) for c in passed)  # 429 here: queue_full, the cap
    assert sum(c[0] == 200 for c in passed) <= QUEUE_MAX


def _stream_clients(http: httpx.Client) -> int:
    return http.get("/api/state").json()["stream"]["clients"]


def test_stream_clients_that_never_read_lose_their_slot(srv: LiveServer) -> None:
    with httpx.Client(base_url=srv.url, timeout=10) as http:
        idle = [idle_websocket(srv.port, "/api/stream") for _ in range(STREAM_MAX)]
        try:
            wait_for(lambda: _stream_clients(http) == STREAM_MAX, 10, "idle clients counted")
            with connect(srv.ws_url, open_timeout=10) as ws:  # every slot is taken
                with pytest.raises(ConnectionClosed) as refused:
                    ws.recv(timeout=10)
                assert refused.value.rcvd is not None and refused.value.rcvd.code == 1013
            # They answer no ping and their sends stall once their buffers fill: within
            # IDLE_S of that they are dropped (uvicorn's keepalive or the hub's send bound).
            wait_for(lambda: _stream_clients(http) == 0, IDLE_S * 4 + 10, "idle evicted")
            with connect(srv.ws_url, open_timeout=10) as ws:  # a real viewer gets in again
                assert '"samples"' in ws.recv(timeout=10)
        finally:
            for s in idle:
                s.close()


def test_viser_clients_that_never_read_lose_their_slot(srv: LiveServer) -> None:
    with httpx.Client(base_url=srv.url, timeout=10) as http:
        viz = http.get("/api/viz")
        if viz.status_code != 200:
            pytest.skip(f"the 3D view is not running here: {viz.text}")
        proto = f"viser-v{viser.__version__}"
        relay = lambda: http.get("/api/viz").json()["relay"]["clients"]  # noqa: E731
        idle = [idle_websocket(srv.port, "/viser", proto) for _ in range(VISER_MAX)]
        try:
            wait_for(lambda: relay() == VISER_MAX, 10, "idle viewers counted")
            wait_for(lambda: relay() == 0, IDLE_S * 4 + 15, "idle viewers evicted")
            late = idle_websocket(srv.port, "/viser", proto)  # a slot is free again
            late.close()
        finally:
            for s in idle:
                s.close()


class _CountingDict(dict):  # type: ignore[type-arg]
    """A dict that counts full scans (``items()``)."""

    scans = 0

    def items(self):  # type: ignore[no-untyped-def]
        type(self).scans += 1
        return super().items()


def test_rejoin_blocks_cost_nothing_until_one_is_due() -> None:
    """2000 removed students: queue calls do not scan the blocks (a lookup per join is all);
    they are scanned when the first block is due, and then they are gone."""
    now = [1000.0]
    cfg = QueueConfig(rejoin_block_s=120.0)
    store = MemoryStore()  # a queue restarting with 4000 blocks (2000 people, name + token)
    store.save_queue(
        QueueSnapshot(
            blocks=[BlockRecord(f"name:s{i}", now[0] + 60.0) for i in range(2000)]
            + [BlockRecord(f"token:{i:064x}", now[0] + 60.0) for i in range(2000)]
        )
    )
    q = ClassQueue(cfg, lecturer_token="lect", clock=lambda: now[0], store=store)
    q.acquire("Holder")
    q.join("x7")  # one removed in the same way, now
    q.remove("lect", "x7")
    assert len(q._s.blocks) == 4002  # x7 by name and by token
    q._s.blocks = _CountingDict(q._s.blocks)  # count from here on
    for i in range(150):
        q.snapshot()
        q.join(f"new {i}")
    assert _CountingDict.scans == 0
    blocked = q._s.blocks
    now[0] += cfg.rejoin_block_s + 1  # every block is due
    q.snapshot()
    # One scan drops the due blocks, one rebuilds the records the store saves.
    assert _CountingDict.scans == 2 and len(blocked) == 0
