"""Fixtures of the browser tests (see ``browser_harness``): one real server and one headless
chromium per module (closed with it, so that no browser idles beside the real-time tests that
run after these)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from browser_harness import (
    ARTIFACTS,
    CHROMIUM,
    CHROMIUM_ARGS,
    Server,
    niced_chromium,
    start_server,
    stop_server,
)

from devkit.cpus import suite_only


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    # One class-queue slot for the whole module (the default 600 s slot ends the operator's
    # lease mid-session on a loaded machine; these tests are not about the queue).
    s = start_server(tmp_path_factory.mktemp("e2e"), slot_s="7200")
    yield s
    code = stop_server(s)
    assert code == 0, s.tail()


@pytest.fixture(scope="module")
def api(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.url, timeout=10.0) as client:
        yield client


@pytest.fixture(scope="module")
def browser(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no chromium at {CHROMIUM}")
    sync_api = pytest.importorskip("playwright.sync_api")
    # Playwright's driver and the browser start off the loop's CPU (suite_only; chromium is
    # pinned by its launcher as well), as a student's browser runs on another machine.
    with suite_only():
        pw = sync_api.sync_playwright().start()
        try:
            b = pw.chromium.launch(
                executable_path=str(niced_chromium(tmp_path_factory.mktemp("chromium"))),
                args=CHROMIUM_ARGS,
                headless=True,
            )
        except BaseException:
            pw.stop()
            raise
    try:
        yield b
        b.close()
    finally:
        pw.stop()


@pytest.fixture(scope="session")
def screenshots() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
