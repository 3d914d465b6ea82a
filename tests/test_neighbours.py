"""Fleet neighbour search: exactly the bodies within R_c (checked against brute force), self
excluded, non-finite bodies never dropped."""

from __future__ import annotations

import numpy as np
import pytest

from guidance.neighbours import find_neighbours, gather


@pytest.mark.parametrize(
    ("n", "side"), [(1, 10.0), (2, 50.0), (48, 1000.0), (400, 6000.0), (300, 1e6)]
)
def test_matches_brute_force(n: int, side: float) -> None:
    rng = np.random.default_rng(n)
    pos = rng.uniform(-side / 2, side / 2, (n, 2))
    idx = find_neighbours(pos, np.arange(n), 101.5)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    for i in range(n):
        assert set(idx[i][idx[i] >= 0].tolist()) == set(np.nonzero(d[i] <= 101.5)[0].tolist())


def test_exactly_at_radius_is_included() -> None:
    pos = np.array([[0.0, 0.0], [101.5, 0.0], [0.0, 101.50001]])
    idx = find_neighbours(pos, np.array([0]), 101.5)
    assert idx[0][idx[0] >= 0].tolist() == [1]


def test_nonfinite_body_is_listed_for_everyone() -> None:
    pos = np.array([[0.0, 0.0], [1e4, 0.0], [np.nan, 0.0]])
    idx = find_neighbours(pos, np.array([0, 1]), 101.5)
    assert [set(r[r >= 0].tolist()) for r in idx] == [{2}, {2}]
    nb = gather(pos, np.zeros((3, 2)), idx)
    assert nb.mask.tolist() == [[True], [True]]
    assert np.isnan(nb.pos_m[0, 0, 0])


def test_queries_subset_and_gather_shapes() -> None:
    pos = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0], [500.0, 0.0]])
    vel = np.arange(8.0).reshape(4, 2)
    idx = find_neighbours(pos, np.array([0, 3]), 15.0)
    nb = gather(pos, vel, idx)
    assert nb.pos_m.shape == (2, 1, 2)
    assert nb.mask.tolist() == [[True], [False]]
    assert nb.vel_mps[0, 0].tolist() == [2.0, 3.0]
