"""Shared fixtures. The law is compiled once per test session (numba caches on disk too).

``make test`` runs the suite on two pytest-xdist workers (``-n 2 --dist loadgroup``): most of
its wall time is live flights waiting on real time, not CPU. Each module is one group (its
module-scoped fixtures, a fleet or a router, are set up once), and every real-SITL module is in
the one group ``sitl``: those instances bind their firmware's fixed ports (PX4 14540+i,
ArduCopter 5760+10i), so they never run side by side.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from guidance.law import Law, make_law, warm_up
from guidance.params import LawParams

_SITL_DIR = Path(__file__).parent / "sitl"


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        path = Path(str(item.fspath))
        group = "sitl" if _SITL_DIR in path.parents else str(path)
        item.add_marker(pytest.mark.xdist_group(group))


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
