"""Which ``Host`` headers the server answers, and the addresses it tells people to open.

DNS rebinding works through a *name* the attacker controls that resolves to this machine, so
the check accepts every IP literal (a rebinding page cannot send one) and only the names this
server is known by: ``localhost``, this machine's host name, the bound host and
``FLEXLAB_ALLOWED_HOSTS`` (``*.example.org`` matches any sub-domain). Anything else gets
400 ``{"code": "bad_host", "field": "host"}`` (a websocket is closed with 1008).

``POST /api/estop`` is reachable from any origin *by design*: stopping the rig must never
depend on a lease, a token or a browser's origin. The Host check still applies to it.
"""

from __future__ import annotations

import ipaddress
import json
import socket
from collections.abc import Iterable

from starlette.types import ASGIApp, Receive, Scope, Send

__all__ = ["HostCheckMiddleware", "allowed_names", "public_urls"]


def _split_host(value: str) -> str:
    """``"[::1]:8000"`` → ``"::1"``, ``"lab.local:8000"`` → ``"lab.local"`` (lower case)."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    if value.count(":") == 1:
        return value.split(":", 1)[0]
    return value


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def allowed_names(bound_host: str, extra: Iterable[str] = ()) -> frozenset[str]:
    """The host names accepted besides IP literals."""
    names = {"localhost", "localhost.localdomain", _split_host(bound_host)}
    for name in (socket.gethostname(), socket.getfqdn()):
        if name:
            names.add(name.lower())
    names.update(h.strip().lower() for h in extra if h.strip())
    names.discard("")
    return frozenset(names)


def host_allowed(header: str, names: frozenset[str]) -> bool:
    host = _split_host(header)
    if not host:
        return False
    if _is_ip(host) or host in names:
        return True
    return any(n.startswith("*.") and host.endswith(n[1:]) for n in names)


class HostCheckMiddleware:
    """Pure ASGI: refuse requests whose Host header is not one of ours (see module doc)."""

    def __init__(self, app: ASGIApp, names: frozenset[str]) -> None:
        self.app = app
        self.names = names

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        header = ""
        for key, value in scope.get("headers", ()):
            if key == b"host":
                header = value.decode("latin-1")
                break
        if host_allowed(header, self.names):
            await self.app(scope, receive, send)
            return
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": "unknown Host"})
            return
        body = json.dumps(
            {
                "code": "bad_host",
                "message": f"Host {header[:100]!r} is not a name of this server; add it to "
                "FLEXLAB_ALLOWED_HOSTS if it should be",
                "field": "host",
            }
        ).encode()
        await send(
            {
                "type": "http.response.start",
                "status": 400,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _lan_address() -> str | None:
    """This machine's address on its default route (a UDP connect sends no packet)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("10.254.254.254", 1))
            address = s.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


def public_urls(host: str, port: int) -> list[str]:
    """The URLs people can open for a server bound to ``host:port``.

    A wildcard bind (0.0.0.0, ::) cannot be opened as such: show loopback for this machine
    and the machine's LAN address (or name) for the students' machines.
    """
    host = host.strip("[]")
    if host in ("0.0.0.0", "::", ""):
        urls = [f"http://127.0.0.1:{port}"]
        lan = _lan_address()
        urls.append(f"http://{lan or socket.gethostname()}:{port}")
        return urls
    shown = f"[{host}]" if ":" in host else host
    return [f"http://{shown}:{port}"]
