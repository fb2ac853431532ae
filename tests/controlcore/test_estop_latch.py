"""The E-STOP latch (controlcore.estop_latch), the rig core's listener (estop_listener) and the
loop process's side of them: real processes, real sockets, real signals.

Expected values come from the protocol: a press is applied by the first cycle that starts
after it, and that cycle's row — the one the latch names — is ESTOP with exactly zero torque
(the supervisor writes 0.0; it is not a computed value that could round).
"""

from __future__ import annotations

import functools
import json
import logging
import multiprocessing as mp
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from controlcore.backend import BackendState
from controlcore.estop_latch import EstopLatch
from controlcore.estop_listener import EstopListener
from controlcore.loop import ControlLoop
from controlcore.loop_process import LoopProcess
from controlcore.safety import Mode
from controlcore.simrig import SimRig

CTX = mp.get_context("spawn")


def _post(url: str, method: str = "POST", headers: str = "") -> tuple[int, dict[str, Any]]:
    host, port = url.split("//")[1].split("/")[0].split(":")
    path = "/" + url.split("//")[1].split("/", 1)[1]
    with socket.create_connection((host, int(port)), timeout=5.0) as sock:
        sock.sendall(f"{method} {path} HTTP/1.1\r\nHost: x\r\n{headers}\r\n".encode())
        data = b""
        while chunk := sock.recv(4096):
            data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body) if body else {}


def test_latch_protocol_in_one_process() -> None:
    latch = EstopLatch(CTX)
    latch.serve(1234)
    assert latch.pending() == 0 and latch.pid == 1234
    n = latch.press()
    assert n == 1 and latch.pending() == 1 and latch.applied(1) is None
    m = latch.press()  # a second presser before the loop looked: one apply covers both
    latch.acknowledge(latch.pending(), seq=41)
    assert latch.pending() == 0
    for k in (n, m):
        done = latch.applied(k)
        assert done is not None and done.seq == 41
    assert latch.wait(m + 1, 0.01).applied is False  # never pressed: the wait runs out
    # Before a new loop process: earlier presses are settled, the kill marker cleared.
    latch.press()
    latch.mark_killed()
    latch.settle()
    assert latch.pending() == 0 and not latch.killed and latch.pid == 1234
    latch.unserved(999)  # a late notice of another process's death changes nothing
    assert latch.pid == 1234
    latch.unserved(1234)
    assert latch.pid == 0


def test_a_press_is_applied_by_the_next_cycle_with_zero_torque() -> None:
    latch = EstopLatch(CTX)
    backend = SimRig(clock="virtual")
    loop = ControlLoop(backend, virtual_time=True, estop_flag=latch)
    try:
        loop.set_reference({"kind": "step", "amplitude": 0.3})
        loop.run()
        loop.run_for(0.05)
        assert loop.mode is Mode.RUNNING
        n = latch.press()
        loop.run_for(0.001)  # one cycle
        done = latch.applied(n)
        assert done is not None
        assert loop.mode is Mode.ESTOP and loop.supervisor.reason == "emergency stop"
        row = loop.ring.read_since(done.seq, max_rows=1)[0][0]
        ix = loop.schema.index
        assert row[ix["mode"]] == float(Mode.ESTOP) and row[ix["torque"]] == 0.0
        assert done.seq == loop.ring.seq - 1  # that cycle's own row, the newest
        beat_at, mode = latch.last_beat()
        assert mode == int(Mode.ESTOP) and beat_at > 0
    finally:
        loop.shutdown()


class _StuckBackend:
    """A sim rig whose reads block (a wedged link) and whose deactivate fails."""

    def __init__(self, inner: Any, block_s: float) -> None:
        self._inner, self._block_s = inner, block_s
        self.stuck = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    def read(self) -> Any:
        if self.stuck:
            time.sleep(self._block_s)
        return self._inner.read()

    def deactivate(self) -> None:
        if self.stuck:
            raise OSError("link down")
        self._inner.deactivate()


def test_wedged_loop_estop_logs_a_failed_deactivate(caplog: pytest.LogCaptureFixture) -> None:
    backend = _StuckBackend(SimRig(clock="realtime"), block_s=1.5)
    assert backend.state is not BackendState.ERROR
    loop = ControlLoop(backend)  # type: ignore[arg-type]
    loop.start()
    try:
        backend.stuck = True
        time.sleep(0.01)  # the loop thread enters a blocking read (it then stays for 1.5 s)
        with caplog.at_level(logging.ERROR, logger="flexlab.loop"):
            assert loop.estop()["mode"] == "ESTOP"  # the command times out after 0.5 s
        assert any("link down" in r.getMessage() for r in caplog.records), caplog.text
        assert "link down" in loop.status(timing=False).backend_error
    finally:
        backend.stuck = False
        loop.shutdown()


def test_listener_refuses_what_is_not_a_press_and_answers_cors() -> None:
    latch = EstopLatch(CTX)
    listener = EstopListener(CTX, latch)
    try:
        listener.wait_ready(60)
        url = listener.url()
        code, body = _post(url)  # no loop serves the latch: said, nothing to kill
        assert code == 200 and body == {"mode": "ESTOP", "applied": False, "loop": "not running"}
        code, body = _post(url.replace("/estop", "/other"))
        assert code == 404 and set(body) == {"code", "message", "field"}
        code, body = _post(url, method="DELETE")
        assert code == 405 and body["code"] == "invalid"
        code, _ = _post(url, method="OPTIONS", headers="Origin: http://a.example\r\n")
        assert code == 204
        code, body = _post(url, method="GET")
        assert code == 200 and body["status"] == "loop_down" and body["loop_pid"] is None
    finally:
        listener.close()
    assert not listener.alive


def _parent(conn: Any, listen: bool) -> None:
    """A stand-in web tier: owns a LoopProcess (and its listener), runs, then waits to die."""
    lp = LoopProcess(
        functools.partial(SimRig, clock="realtime"),
        estop_listen=("127.0.0.1", 0) if listen else None,
        isolate_cpu=False,
    )
    lp.run()
    listener = lp.estop_listener
    conn.send((lp.pid, listener.pid if listener else None, lp.estop_url()))
    time.sleep(120)


def _gone(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return True
    return state in ("Z", "X")


def _wait_gone(pid: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _gone(pid):
            return True
        time.sleep(0.02)  # polling /proc, bounded by the deadline
    return False


def test_the_loop_and_listener_leave_with_their_parent() -> None:
    parent_end, child_end = CTX.Pipe()
    parent = CTX.Process(target=_parent, args=(child_end, True))  # not daemonic: it has children
    parent.start()
    loop_pid = listener_pid = 0
    try:
        assert parent_end.poll(120), "the stand-in web tier did not start its loop"
        loop_pid, listener_pid, url = parent_end.recv()
        code, body = _post(url, method="GET")
        assert code == 200 and body["loop_pid"] == loop_pid and body["mode"] in ("RUNNING", "FAULT")
        os.kill(parent.pid, signal.SIGKILL)
        # The loop: at once (its command pipe closed); the listener: within its 1 s poll.
        assert _wait_gone(loop_pid, 10), "the loop process outlived its parent"
        assert _wait_gone(listener_pid, 10), "the E-STOP listener outlived its parent"
    finally:
        for pid in (loop_pid, listener_pid):
            if pid and not _gone(pid):
                os.kill(pid, signal.SIGKILL)
        parent.join(5)


def test_estop_of_a_stopped_loop_process_kills_it_as_an_estop() -> None:
    lp = LoopProcess(functools.partial(SimRig, clock="realtime"))
    try:
        pid = lp.pid
        os.kill(pid, signal.SIGSTOP)
        deadline = time.monotonic() + 5
        while not lp.status().stalled:  # no cycle for 0.1 s; status() never waits on the pipe
            assert time.monotonic() < deadline, "the stall was not seen"
            time.sleep(0.02)
        assert lp.quick_status().stalled
        assert lp.estop() == {"mode": "ESTOP", "killed": True}
        status = lp.status()
        assert status.alive is False and status.mode == "ESTOP"
        assert status.reason.startswith("emergency stop: the loop did not apply it within 0.5 s")
        assert lp.reset()["mode"] == "IDLE"  # one Reset: the forcing press is settled
        assert lp.pid != pid
        assert lp.status().mode == "IDLE"
    finally:
        lp.shutdown()
