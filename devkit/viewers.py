"""Scripted viewers of the 3D view: what a browser tab says and hears on viser's websocket.

Used by the tests (tests/test_viz.py, tests/server) and the benchmarks (bench/bench_viewers.py,
bench/bench_class.py), with ``relay_server``: the routes on a real uvicorn server on loopback.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator

import msgspec
import uvicorn
import viser
import websockets
import websockets.sync.client
import zstandard
from fastapi import FastAPI

from server.viz import attach_scene, router

VISER_PROTOCOL = f"viser-v{viser.__version__}"


#: A browser's first message, its camera: viser makes a connection a client (connect callbacks,
#: per-client GUI) only then.
CAMERA_HELLO = msgspec.msgpack.encode(
    {
        "type": "ViewerCameraMessage",
        "wxyz": (1.0, 0.0, 0.0, 0.0),
        "position": (1.0, -1.0, 1.0),
        "fov": 1.0,
        "near": 0.01,
        "far": 100.0,
        "image_height": 480,
        "image_width": 640,
        "look_at": (0.0, 0.0, 0.0),
        "up_direction": (0.0, 0.0, 1.0),
    }
)


def decode_viser_frame(data: bytes) -> list[dict]:
    """viser's server → client frame: sizes, zstd msgpack of the messages, raw buffers."""
    inner_len = int.from_bytes(data[0:8], "little")
    comp_len = int.from_bytes(data[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(
        data[16 : 16 + comp_len], max_output_size=inner_len
    )
    return msgspec.msgpack.decode(inner)["messages"]


class Viewer:
    """A scripted browser tab on ``WS /viser``: reads viser's messages, sends GUI updates."""

    def __init__(self, base: str, view: str | None = None) -> None:
        """``view``: the page's view tag (``/viser?view=<tag>``), as a console page sends it."""
        self.ws = websockets.sync.client.connect(
            f"{base}/viser" + (f"?view={view}" if view else ""),
            subprotocols=[websockets.Subprotocol(VISER_PROTOCOL)],
            max_size=None,
            compression=None,
            open_timeout=10,
        )
        self.seen: list[dict] = []
        self.ws.send(CAMERA_HELLO)

    def wait_for(self, pred, timeout: float = 10.0) -> dict:
        """The first message (already seen or arriving within ``timeout``) matching ``pred``."""
        for m in self.seen:
            if pred(m):
                return m
        deadline = time.monotonic() + timeout
        while True:
            data = self.ws.recv(timeout=max(deadline - time.monotonic(), 0.001))
            for m in decode_viser_frame(data):
                self.seen.append(m)
                if pred(m):
                    return m

    def gui_uuid(self, label: str) -> str:
        return self.wait_for(lambda m: m.get("props", {}).get("label") == label)["uuid"]

    def send_gui(self, uuid: str, value: object) -> None:
        msg = {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}}
        self.ws.send(msgspec.msgpack.encode(msg))

    def echo(self, uuid: str, timeout: float = 10.0) -> dict:
        """The next GUI update the server sends this viewer for ``uuid``."""
        start = len(self.seen)
        deadline = time.monotonic() + timeout
        while True:
            for m in self.seen[start:]:
                if m["type"] == "GuiUpdateMessage" and m["uuid"] == uuid:
                    return m["updates"]
            start = len(self.seen)
            data = self.ws.recv(timeout=max(deadline - time.monotonic(), 0.001))
            self.seen.extend(decode_viser_frame(data))

    def close(self) -> None:
        self.ws.close()


@contextlib.contextmanager
def relay_server(scene: object, max_relay_clients: int) -> Iterator[tuple[str, FastAPI]]:
    """A real uvicorn server on loopback serving the 3D view's routes for ``scene``; yields
    its ``ws://`` base URL and the app."""
    app = FastAPI()
    app.include_router(router)
    attach_scene(app, scene, max_relay_clients=max_relay_clients)  # type: ignore[arg-type]
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(1024)
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", lifespan="off"))
    th = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    th.start()
    deadline = time.monotonic() + 20.0
    while not server.started:  # bounded poll: uvicorn has no start event to wait on
        if time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start within 20 s")
        time.sleep(0.005)
    try:
        yield f"ws://127.0.0.1:{sock.getsockname()[1]}", app
    finally:
        server.should_exit = True
        th.join(timeout=10)
        sock.close()
