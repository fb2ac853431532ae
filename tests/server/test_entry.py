"""``flexlab serve`` as a user starts it: settings from the environment and flags, the address it
prints, a clean Ctrl-C, the offline API docs, the Host check and the stream cap (issue 14
items 1, 2, 10; issue 13 items 7, 8). Real processes, real sockets.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from server_harness import LECTURER_TOKEN, ROOT, LiveServer
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _serve(tmp: Path, args: list[str], env: dict[str, str]) -> subprocess.Popen[str]:
    """``flexlab serve ARGS`` in its own process group (as a terminal runs it)."""
    tmp.mkdir(parents=True, exist_ok=True)
    full = {
        **{k: v for k, v in os.environ.items() if not k.startswith("FLEXLAB_")},
        "FLEXLAB_DATA_DIR": str(tmp / "runs"),
        "FLEXLAB_VISER_PORT": "0",
        "PYTHONPATH": str(ROOT),
        **env,
    }
    return subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", *args],
        env=full,
        cwd=tmp,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )


def _wait_health(port: int, proc: subprocess.Popen[str], timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"server exited {proc.returncode}: {proc.stdout.read()}")
        try:
            r = httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1.0)
            if r.status_code == 200:
                return r.json()
        except httpx.TransportError:
            pass
        time.sleep(0.1)  # polling a server that is still starting, bounded by the deadline
    raise AssertionError("server not healthy in time")


def _ctrl_c(proc: subprocess.Popen[str]) -> str:
    """SIGINT to the whole process group, as a terminal's Ctrl-C; returns all output once
    every process of the group (loop, simulation worker, resource tracker) is gone."""
    os.killpg(proc.pid, signal.SIGINT)
    out, _ = proc.communicate(timeout=60)  # EOF: every process holding the pipe has exited
    assert proc.returncode == 0, out
    return out


@pytest.fixture
def servers(tmp_path: Path) -> Iterator[list[subprocess.Popen[str]]]:
    started: list[subprocess.Popen[str]] = []
    yield started
    for proc in started:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


def test_environment_configures_serve_and_flags_win(
    tmp_path: Path, servers: list[subprocess.Popen[str]]
) -> None:
    env_port, flag_port = _free_port(), _free_port()
    # A: everything from the environment (host, port, token, backend), as the README says.
    a = _serve(
        tmp_path / "a",
        [],
        {
            "FLEXLAB_HOST": "0.0.0.0",
            "FLEXLAB_PORT": str(env_port),
            "FLEXLAB_LECTURER_TOKEN": LECTURER_TOKEN,
            "FLEXLAB_BACKEND": "sim",
        },
    )
    # B: a flag beats the environment.
    b = _serve(tmp_path / "b", ["--port", str(flag_port), "--no-viser"], {"FLEXLAB_PORT": "1"})
    servers += [a, b]
    assert _wait_health(env_port, a)["backend"] == "sim"
    assert _wait_health(flag_port, b)["status"] == "ok"
    # A binds every interface: its LAN address answers too (the Host check takes IPs).
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect(("10.254.254.254", 1))
        lan = s.getsockname()[0]
    assert httpx.get(f"http://{lan}:{env_port}/api/health", timeout=5).status_code == 200
    # A simulation (starts the worker process) and a short run, then Ctrl-C.
    assert (
        httpx.post(
            f"http://127.0.0.1:{env_port}/api/simulate", json={"duration_s": 0.2}, timeout=120
        ).status_code
        == 200
    )
    out_a = _ctrl_c(a)
    out_b = _ctrl_c(b)
    # The start-up line names addresses one can open, never the wildcard.
    line = next(x for x in out_a.splitlines() if "FlexLink Lab on" in x)
    assert f"http://127.0.0.1:{env_port}" in line and "0.0.0.0" not in line, line
    assert re.search(rf"http://{re.escape(lan)}:{env_port}", line), line
    # Issue 14 item 10: a clean shutdown leaks no semaphore or shared memory.
    for out in (out_a, out_b):
        assert "leaked" not in out and "resource_tracker" not in out, out[-3000:]
        assert "Traceback" not in out, out[-3000:]


@pytest.mark.parametrize(
    ("env", "field", "words"),
    [
        ({"FLEXLAB_HOST": "0.0.0.0"}, "lecturer_token", "FLEXLAB_LECTURER_TOKEN"),
        ({"FLEXLAB_BACKEND": "warp-drive"}, "backend", "choose from sim, serial"),
        ({"FLEXLAB_PORT": "99999"}, "port", "65535"),
    ],
)
def test_refused_settings_name_the_field(
    tmp_path: Path, env: dict[str, str], field: str, words: str
) -> None:
    proc = _serve(tmp_path, [], env)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 2, out
    assert f"flexlab: error: {field}: " in out and words in out, out


def test_docs_are_served_offline_and_hosts_are_checked(live: LiveServer) -> None:
    """/docs and /redoc reference no other host, and their assets are here."""
    for page in ("/docs", "/redoc"):
        r = httpx.get(live.url + page, timeout=10)
        assert r.status_code == 200, page
        urls = re.findall(r"""(?:src|href)=["']([^"']+)["']|url: ?["']([^"']+)["']""", r.text)
        urls = [u for pair in urls for u in pair if u]
        assert urls, r.text
        for url in urls:
            assert url.startswith("/"), (page, url)  # same host only
            asset = httpx.get(live.url + url, timeout=60)  # openapi.json: built on first use
            assert asset.status_code == 200, (page, url)
        assert "googleapis" not in r.text and "cdn" not in r.text.lower()
    # Host header: a name this server does not go by is refused (DNS rebinding), IPs pass.
    r = httpx.get(live.url + "/api/health", headers={"Host": "evil.example:80"}, timeout=10)
    assert r.status_code == 400 and r.json() == {**r.json(), "code": "bad_host", "field": "host"}
    for host in ("localhost", f"127.0.0.1:{live.port}", socket.gethostname()):
        assert httpx.get(live.url + "/api/health", headers={"Host": host}).status_code == 200
    # e-stop is accepted from any origin (by design), under the same Host rule.
    r = httpx.post(live.url + "/api/estop", headers={"Origin": "http://elsewhere.example"})
    assert r.status_code == 200
    httpx.post(live.url + "/api/reset", headers={"Authorization": f"Bearer {LECTURER_TOKEN}"})


def test_stream_cap_closes_with_1013(tmp_path: Path) -> None:
    from server_harness import start_server

    srv = start_server(tmp_path / "data", stream_max_clients="2", viser="false")
    try:
        with connect(srv.ws_url) as one, connect(srv.ws_url) as two:
            assert one.recv(timeout=5) and two.recv(timeout=5)
            with connect(srv.ws_url) as third:
                with pytest.raises(Exception) as closed:
                    third.recv(timeout=5)
            assert not isinstance(closed.value, InvalidStatus)  # not a bare HTTP 403
            assert third.close_code == 1013 and third.close_reason == "too many clients"
    finally:
        srv.stop()
