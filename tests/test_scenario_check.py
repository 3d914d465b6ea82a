"""check_assumptions by the cell list gives what the all-pairs computation gave (issue 14)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import sim_bridge.scenario as scen
from guidance.neighbours import closest_between, closest_pair
from sim_bridge.obstacles import ObstacleSpec
from sim_bridge.scenario import AgentSpec, Scenario, check_assumptions


def _dense_between(a: np.ndarray, b: np.ndarray, within_m: float) -> float:
    return float(np.linalg.norm(a[:, None] - b[None], axis=-1).min())


def _scenario(n: int, side_m: float, seed: int) -> Scenario:
    rng = np.random.default_rng(seed)
    starts = rng.uniform(0, side_m, (n, 2))
    goals = rng.uniform(0, side_m, (n, 2))
    agents = tuple(
        AgentSpec(f"a{i}", (float(s[0]), float(s[1])), (float(g[0]), float(g[1])))
        for i, (s, g) in enumerate(zip(starts, goals, strict=True))
    )
    obstacles = (
        ObstacleSpec("c", "constant", start=(10.0, 20.0), velocity=(3.0, 1.0)),
        ObstacleSpec(
            "r", "circle", center=(side_m / 2, side_m / 2), radius_m=side_m / 3, speed_mps=4.0
        ),
        ObstacleSpec(
            "v",
            "v_formation",
            count=6,
            start=(0.0, side_m / 2),
            velocity=(2.0, 0.0),
            spacing_m=15.0,
        ),
    )
    return Scenario("rand", 200.0, agents, obstacles=obstacles)


@pytest.mark.parametrize(
    ("n", "side_m", "seed"), [(40, 600.0, 0), (150, 2500.0, 1), (300, 400.0, 2)]
)
def test_cell_list_checks_equal_all_pairs(
    n: int, side_m: float, seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    sc = _scenario(n, side_m, seed)
    fast = [str(v) for v in check_assumptions(sc)]
    monkeypatch.setattr(
        scen, "_min_pair", lambda pts, within, first=None: scen._min_pair_all(pts, first)
    )
    monkeypatch.setattr(scen, "closest_between", _dense_between)
    slow = [str(v) for v in check_assumptions(sc)]
    assert fast == slow and fast  # and something to compare: these violate a few


def test_closest_pair_and_between_match_brute_force() -> None:
    rng = np.random.default_rng(5)
    for _ in range(20):
        pts = rng.uniform(0, 100, (int(rng.integers(2, 80)), 2))
        pts[int(rng.integers(len(pts)))] = pts[0]  # ties and coincident points
        d_all = scen._min_pair_all(pts)
        assert closest_pair(pts, d_all[0] + 1.0) == d_all
        assert closest_pair(pts, d_all[0] * 0.5)[0] in (math.inf, d_all[0])
        first = int(rng.integers(1, len(pts)))
        assert closest_pair(pts, 200.0, first) == scen._min_pair_all(pts, first)
        b = rng.uniform(0, 100, (7, 2))
        assert closest_between(pts, b, 200.0) == pytest.approx(_dense_between(pts, b, 0), abs=1e-12)
