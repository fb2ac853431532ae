"""Shared fixtures. Tests import the packages from the working tree."""

from __future__ import annotations

import pytest

from controlcore.model import FlexLinkModel
from controlcore.params import FlexLinkParams


@pytest.fixture(scope="session")
def paper_params() -> FlexLinkParams:
    return FlexLinkParams.paper()


@pytest.fixture(scope="session")
def model3(paper_params: FlexLinkParams) -> FlexLinkModel:
    return FlexLinkModel(paper_params, 3)
