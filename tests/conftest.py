"""Shared fixtures. The law is compiled once per test session (numba caches on disk too)."""

from __future__ import annotations

import numpy as np
import pytest

from guidance.law import Law, make_law, warm_up
from guidance.params import LawParams


@pytest.fixture(scope="session")
def paper_params() -> LawParams:
    return LawParams()


@pytest.fixture(scope="session")
def law(paper_params: LawParams) -> Law:
    lw = make_law(paper_params)
    warm_up(lw)
    return lw


@pytest.fixture(scope="session")
def calm_law() -> Law:
    """The paper's law with zero mean wind (for rotation symmetry and kinematic checks)."""
    lw = make_law(LawParams(w_av=(0.0, 0.0)))
    warm_up(lw)
    return lw


def rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])
