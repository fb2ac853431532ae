"""Shared fixtures. Tests import the packages from the working tree."""

from __future__ import annotations

import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams
from devkit.live_server import LiveServer, start_server


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """A real server shared by a module's tests that need one but not their own (viser on,
    ephemeral ports, the shipped limits).

    Per module, not per session: on 2 CPUs one loop can have a CPU to itself, so a session
    server would hold it while every module's own server ran its loop best-effort beside
    the suite (and faulted at the shipped limits). One test server at a time keeps it.
    """
    # Leases here must outlive a slow module on a loaded machine (expiry has its own test
    # and server in test_lease_restart.py).
    server = start_server(tmp_path_factory.mktemp("data"), lease_ttl_s="600")
    yield server
    code = server.stop()
    assert code == 0, server.tail()


@pytest.fixture(scope="session")
def paper_params() -> FlexLinkParams:
    return FlexLinkParams.paper()


@pytest.fixture(scope="session")
def model3(paper_params: FlexLinkParams) -> FlexLinkModel:
    return FlexLinkModel(paper_params, 3)


def pytest_report_header(config: pytest.Config) -> list[str]:
    """Where the suite runs, and whether the loop CPU its servers claim is free: a FlexLink
    server already running on this machine holds it, and the suite's servers then run their
    loops best-effort, where the shipped limits may FAULT (the reason says so)."""
    from controlcore import realtime
    from devkit.cpus import LOOP_CPU, suite_cpus

    lines = [f"flexlab: servers' loop cpu {LOOP_CPU}; beside a server the suite keeps to cpus "
             f"{suite_cpus()}"]  # fmt: skip
    if LOOP_CPU is not None and LOOP_CPU in realtime.held_cpus():
        lines.append(
            f"flexlab: WARNING cpu {LOOP_CPU} is held by another FlexLink loop on this machine "
            f"({realtime.cpu_lock_dir()}): the suite's loops run best-effort"
        )
    return lines


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Start the newcomer's fresh-venv install now if its tests will run (see
    tests/test_newcomer.py): it then runs beside the rest of the suite."""
    if not any(item.path.name == "test_newcomer.py" for item in items):
        return
    import test_newcomer

    root = Path(tempfile.mkdtemp(prefix="flexlab-newcomer-"))
    config.stash[test_newcomer.INSTALL_KEY] = test_newcomer.start_install(root)


def pytest_unconfigure(config: pytest.Config) -> None:
    import shutil
    import sys

    newcomer = sys.modules.get("test_newcomer")
    started = config.stash.get(newcomer.INSTALL_KEY, None) if newcomer else None
    if started is not None:
        venv, proc, _ = started
        if proc.poll() is None:  # the run was cut short: do not leave pip behind
            proc.kill()
            proc.wait()
        shutil.rmtree(venv.parent, ignore_errors=True)
