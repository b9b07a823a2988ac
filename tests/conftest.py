"""Shared fixtures."""

from __future__ import annotations

import numpy as np
import pytest

import sacclf_core
from sacclf_core import design_clf, make_system


@pytest.fixture(params=["nct", "satellite"])
def system_name(request: pytest.FixtureRequest) -> str:
    return request.param


@pytest.fixture
def system(system_name: str) -> sacclf_core.ControlAffineSystem:
    return make_system(system_name)


@pytest.fixture
def clf(system: sacclf_core.ControlAffineSystem) -> sacclf_core.QuadraticCLF:
    return design_clf(system)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
