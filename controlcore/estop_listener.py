"""The rig core's own E-STOP door: a tiny HTTP listener in a process of its own.

Why a process beside the web tier (and not a route of it, nor a thread of the loop's process):
the web tier's event loop, thread pool, locks and database can all be busy or frozen (a burst
of requests, a locked ``lab.db``, SIGSTOP), and a thread in the loop's process would take the
loop's GIL for every request it parses. This process does nothing but wait on its socket; a
press sets the shared :class:`~controlcore.estop_latch.EstopLatch`, which the loop applies at
its next cycle start, and the answer says when the loop wrote the torque-0 row. Where allowed
(root) it runs at SCHED_FIFO below the loop, so a busy web tier on the same CPU never delays
it. It is stdlib only and imports nothing of ``server`` or ``hw``.

HTTP (no token, like ``POST /api/estop``; any origin may call it, as a stop must never depend
on the page it comes from):

- ``POST /estop`` → 200 ``{"mode": "ESTOP", "applied": true, "press", "applied_at_s", "seq",
  "received_at_s"}`` (monotonic seconds of this machine). If the loop does not apply it within
  ``kill_after_s`` its process is killed (``"killed": true``): no process then drives the rig,
  and the device's own watchdog holds the output at zero.
- ``GET /estop`` → the rig core's health as the loop stamps it every cycle (``status`` ok,
  stalled or loop_down; ``mode``; ``loop_cycle_age_s``), answered without the web tier;
  ``OPTIONS`` → the CORS preflight.

Bounded: request heads of at most 8 KiB, 5 s to send one, at most 256 open connections (the
oldest is dropped); one response per connection.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Any

from .estop_latch import EstopLatch

__all__ = ["EstopListener", "ESTOP_PATH"]

ESTOP_PATH = "/estop"
_PATHS = (ESTOP_PATH, "/api/estop")  # the API's path too, so one URL shape serves both
#: As controlcore.signals.Mode numbers them (kept here: this module imports nothing heavy).
_MODE_NAMES = {0: "IDLE", 1: "RUNNING", 2: "FAULT", 3: "ESTOP"}
#: [s] without a cycle: stalled (the same rule as controlcore.loop_process.STALL_AFTER_S).
STALL_AFTER_S = 0.1
_MAX_HEAD = 8192
_MAX_BODY = 4096
_IDLE_S = 5.0
_MAX_CONNS = 256
_TICK_S = 2e-4  # select timeout while a press waits for the loop (sleeps, never spins)
_FIFO_PRIORITY = 5  # below the loop's 10 (controlcore.realtime), above every normal task


@dataclass
class _Conn:
    sock: socket.socket
    opened: float
    buf: bytearray = field(default_factory=bytearray)
    press: int = 0  # waiting for this press to be applied
    received: float = 0.0
    origin: str = ""


def _cors(origin: str) -> str:
    return (
        f"Access-Control-Allow-Origin: {origin or '*'}\r\n"
        "Vary: Origin\r\n"
        "Access-Control-Allow-Methods: POST, GET, OPTIONS\r\n"
        "Access-Control-Allow-Headers: *\r\n"
        "Access-Control-Allow-Private-Network: true\r\n"
        "Access-Control-Max-Age: 600\r\n"
    )


def _response(status: str, body: dict[str, Any] | None, origin: str) -> bytes:
    data = b"" if body is None else json.dumps(body).encode()
    head = (
        f"HTTP/1.1 {status}\r\n{_cors(origin)}"
        + ("Content-Type: application/json\r\n" if body is not None else "")
        + f"Content-Length: {len(data)}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n"
    )
    return head.encode() + data


def _error(status: str, code: str, message: str, origin: str) -> bytes:
    return _response(status, {"code": code, "message": message, "field": None}, origin)


class _Server:
    """The listener's event loop (in its own process)."""

    def __init__(
        self, sock: socket.socket, latch: EstopLatch, kill_after_s: float, parent_pid: int
    ) -> None:
        self.sock = sock
        self.parent_pid = parent_pid
        self.latch = latch
        self.kill_after_s = kill_after_s
        self.sel = selectors.DefaultSelector()
        self.conns: dict[int, _Conn] = {}
        sock.setblocking(False)
        self.sel.register(sock, selectors.EVENT_READ, None)

    def serve_forever(self) -> None:
        # Ends with the process that started it (the rig core it belongs to): polled once a
        # second, as PR_SET_PDEATHSIG follows the starting *thread*, not the process.
        while os.getppid() == self.parent_pid:
            waiting = any(c.press for c in self.conns.values())
            for key, _ in self.sel.select(_TICK_S if waiting else 1.0):
                if key.data is None:
                    self._accept()
                else:
                    self._read(key.data)
            self._settle()
            self._expire()

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # out of descriptors, for instance: the next turn tries again
            if len(self.conns) >= _MAX_CONNS:
                oldest = min(self.conns.values(), key=lambda c: c.opened)
                self._close(oldest)
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(sock, time.monotonic())
            self.conns[sock.fileno()] = conn
            self.sel.register(sock, selectors.EVENT_READ, conn)

    def _read(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._close(conn)
            return
        if conn.press:
            return  # one request per connection; the rest is ignored
        conn.buf += data
        end = conn.buf.find(b"\r\n\r\n")
        if end < 0:
            if len(conn.buf) > _MAX_HEAD:
                self._send(conn, _error("431 Request Header Fields Too Large", "invalid",
                                        "request head too large", ""))  # fmt: skip
            return
        head = bytes(conn.buf[:end]).decode("latin-1")
        lines = head.split("\r\n")
        parts = lines[0].split(" ")
        headers = {}
        for line in lines[1:]:
            name, _, value = line.partition(":")
            headers[name.strip().lower()] = value.strip()
        origin = headers.get("origin", "")
        if any(c in origin for c in "\r\n"):
            origin = ""
        if len(parts) != 3:
            self._send(conn, _error("400 Bad Request", "invalid", "bad request line", origin))
            return
        method, target = parts[0], parts[1].split("?", 1)[0]
        try:
            length = int(headers.get("content-length", "0") or 0)
        except ValueError:
            length = -1
        if not 0 <= length <= _MAX_BODY:
            self._send(conn, _error("400 Bad Request", "invalid", "bad content-length", origin))
            return
        if target not in _PATHS:
            self._send(conn, _error("404 Not Found", "not_found", f"POST {ESTOP_PATH}", origin))
        elif method == "OPTIONS":
            self._send(conn, _response("204 No Content", None, origin))
        elif method == "GET":
            self._send(conn, _response("200 OK", self._health(), origin))
        elif method == "POST":
            # The body (if any) is not read: nothing in it changes what a stop does.
            conn.received = time.monotonic()
            conn.origin = origin
            if self.latch.pid == 0:
                body = {"mode": "ESTOP", "applied": False, "loop": "not running"}
                self._send(conn, _response("200 OK", body, origin))
                return
            conn.press = self.latch.press()
            self._settle()
        else:
            self._send(conn, _error("405 Method Not Allowed", "invalid", f"POST {ESTOP_PATH}",
                                    origin))  # fmt: skip

    def _health(self) -> dict[str, Any]:
        """The rig core as the loop stamps it each cycle: no web tier involved."""
        latch = self.latch
        beat_at, mode = latch.last_beat()
        age = time.monotonic() - beat_at if beat_at > 0 else None
        pid = latch.pid
        if pid == 0:
            status = "loop_down"
        elif age is not None and age > STALL_AFTER_S:
            status = "stalled"
        else:
            status = "ok"
        return {
            "status": status,
            "mode": _MODE_NAMES.get(mode, str(mode)),
            "loop_cycle_age_s": age,
            "presses": latch.presses,
            "loop_pid": pid or None,
            "listener_pid": os.getpid(),
            "post": ESTOP_PATH,
        }

    def _settle(self) -> None:
        """Answer the presses the loop applied; enforce those it did not, in time, by a kill."""
        now = time.monotonic()
        for conn in [c for c in self.conns.values() if c.press]:
            done = self.latch.applied(conn.press)
            body: dict[str, Any] = {"mode": "ESTOP", "press": conn.press,
                                    "received_at_s": conn.received}  # fmt: skip
            if done is not None:
                body.update(applied=True, applied_at_s=done.applied_at, seq=done.seq)
            elif now - conn.received >= self.kill_after_s:
                body.update(applied=False, killed=self._kill())
            else:
                continue
            conn.press = 0
            self._send(conn, _response("200 OK", body, conn.origin))

    def _kill(self) -> bool:
        pid = self.latch.pid
        if pid <= 0:
            return False
        self.latch.mark_killed()  # first: the loop's handle must read the death as an e-stop
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            return False
        print(f"flexlab estop: loop process {pid} did not apply an E-STOP within "
              f"{self.kill_after_s:g} s: killed", file=sys.stderr, flush=True)  # fmt: skip
        return True

    def _expire(self) -> None:
        now = time.monotonic()
        for conn in [c for c in self.conns.values() if not c.press and now - c.opened > _IDLE_S]:
            self._close(conn)

    def _send(self, conn: _Conn, data: bytes) -> None:
        try:
            conn.sock.setblocking(True)
            conn.sock.settimeout(0.05)  # a reply is < 1 KiB: the kernel buffer takes it
            conn.sock.sendall(data)
        except OSError:
            pass
        self._close(conn)

    def _close(self, conn: _Conn) -> None:
        fd = conn.sock.fileno()
        if fd >= 0:
            try:
                self.sel.unregister(conn.sock)
            except (KeyError, ValueError):
                pass
            self.conns.pop(fd, None)
        try:
            conn.sock.close()
        except OSError:
            pass


def _protect() -> str:
    """Run ahead of the web tier where allowed. Returns how it is scheduled."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(_FIFO_PRIORITY))
        return f"SCHED_FIFO {_FIFO_PRIORITY}"
    except (OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        return "nice -10"
    except OSError:
        return "normal priority (not permitted to raise it)"


def _listener_main(host: str, port: int, latch: EstopLatch, kill_after_s: float,
                   conn: Any, parent_pid: int, avoid_cpu: int | None) -> None:  # fmt: skip
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the server's Ctrl-C is the parent's to handle
    if avoid_cpu is not None and hasattr(os, "sched_setaffinity"):
        others = os.sched_getaffinity(0) - {avoid_cpu}
        if others:
            os.sched_setaffinity(0, others)
    sched = _protect()
    try:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((host, port))
        sock.listen(128)
    except OSError as exc:
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", sock.getsockname()[1], sched))
    conn.close()
    _Server(sock, latch, kill_after_s, parent_pid).serve_forever()


class EstopListener:
    """Start (in the parent) and own the listener process.

    ``host``/``port``: where it binds (port 0: any free port; ``port`` then tells which).
    ``kill_after_s``: how long a press waits for the loop before its process is killed.
    ``avoid_cpu``: a CPU the listener keeps off (the loop's own).
    The process starts at once; :meth:`wait_ready` waits for its socket (so the caller can
    start the loop process meanwhile).
    """

    def __init__(self, ctx: Any, latch: EstopLatch, host: str = "127.0.0.1", port: int = 0,
                 *, kill_after_s: float = 0.5, avoid_cpu: int | None = None) -> None:  # fmt: skip
        self.host = host
        self.port = 0
        self.scheduling = ""
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_listener_main,
            args=(host, port, latch, kill_after_s, child, os.getpid(), avoid_cpu),
            name="flexlab-estop",
            daemon=True,
        )
        self._proc.start()
        child.close()

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Until it listens; RuntimeError (naming the address) if it cannot."""
        if self.port:
            return
        conn = self._conn
        try:
            if not conn.poll(timeout_s):
                self.close()
                raise RuntimeError("the E-STOP listener did not start in time")
            msg = conn.recv()
        except EOFError as exc:
            raise RuntimeError("the E-STOP listener exited at start") from exc
        finally:
            conn.close()
        if msg[0] != "ready":
            self._proc.join(1.0)
            raise RuntimeError(f"the E-STOP listener cannot listen on {self.host}: {msg[1]}")
        self.port = msg[1]
        self.scheduling = msg[2]

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    @property
    def alive(self) -> bool:
        return self._proc.is_alive()

    def url(self, host: str | None = None) -> str:
        """The press URL, with ``host`` (e.g. the name a browser reached the server by)."""
        host = host or self.host
        if host in ("0.0.0.0", "::", ""):
            host = "127.0.0.1"
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}{ESTOP_PATH}"

    def close(self) -> None:
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join(2.0)
