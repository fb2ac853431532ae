"""Shared fixtures. Tests import the packages from the working tree."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams


@pytest.fixture(scope="session")
def paper_params() -> FlexLinkParams:
    return FlexLinkParams.paper()


@pytest.fixture(scope="session")
def model3(paper_params: FlexLinkParams) -> FlexLinkModel:
    return FlexLinkModel(paper_params, 3)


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
