"""Serve the app on a listening socket inherited as a file descriptor (used by the fixtures).

    python devkit/serve_fd.py <fd>         settings from FLEXLAB_* environment variables

Imports live inside ``main()``: the loop and simulation processes are spawned, and a spawned
child re-imports this file as its ``__mp_main__`` — it should not pay for FastAPI and uvicorn.
"""

from __future__ import annotations

import sys


def main() -> None:
    import faulthandler
    import signal
    import socket

    from server.config import Settings
    from server.main import run_server

    faulthandler.register(signal.SIGUSR1, all_threads=True)  # stack dump on demand (hangs)
    sock = socket.socket(fileno=int(sys.argv[1]))
    run_server(Settings(), sockets=[sock])


if __name__ == "__main__":
    main()
