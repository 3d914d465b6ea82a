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


def test_hypot_tests_answer_exactly_as_hypot() -> None:
    """hypot_gt / hypot_le (the square unless within 1e-9 of r) give the compiled math.hypot's
    answer (libm's, what the kernels called before; CPython's own hypot can differ by an ulp):
    on random points, on points at r to the ulp (where the square and hypot can disagree), and
    on zero, subnormal, huge, inf and NaN coordinates."""
    import math

    from numba import njit

    from guidance.neighbours import hypot_gt, hypot_le

    hypot = njit(lambda x, y: math.hypot(x, y))

    rng = np.random.default_rng(7)
    cases = [(float(x), float(y), float(r)) for x, y, r in rng.uniform(-200, 200, (4000, 3))]
    for _ in range(4000):  # on the circle, then nudged by a few ulp either way
        a, r = rng.uniform(0, 2 * math.pi), float(rng.uniform(1e-3, 1e4))
        x, y = r * math.cos(a), r * math.sin(a)
        for k in range(-3, 4):
            cases.append((x, y, hypot(x, y) + k * math.ulp(r)))
    odd = [0.0, 5e-324, 1e-200, 1e200, 1e308, math.inf, -math.inf, math.nan, 3.0]
    cases += [(x, y, r) for x in odd for y in odd for r in (0.0, 1e-300, 4.0, 1e300, math.inf)]
    for x, y, r in cases:
        r = abs(r)
        h = hypot(x, y)
        assert hypot_gt(x, y, r) == (h > r), (x, y, r)
        assert hypot_le(x, y, r) == (h <= r), (x, y, r)
