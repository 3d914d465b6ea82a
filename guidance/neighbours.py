"""Neighbour search for a fleet: which bodies lie within R_c of each agent, as the padded
``(N, K, 2)`` arrays the law takes. A cell list (cells of side R_c, 3 x 3 cells searched per
agent), so the cost grows with N times the local density, not N^2.

Pure numerics (numpy + numba). Used by the batch simulator and the benchmarks.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .law import Neighbours

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


_HYP_LO = 1.0 - 1e-9  # squared-distance margins around r^2: sqrt(x^2 + y^2) and hypot(x, y)
_HYP_HI = 1.0 + 1e-9  # differ by a few ulp (~1e-15 relative), far inside 1e-9


@njit(cache=True)
def hypot_gt(x: float, y: float, r: float) -> bool:
    """Exactly ``math.hypot(x, y) > r`` (r >= 0), at the cost of a square unless (x, y) lies
    within 1e-9 (relative) of r: libm's hypot is ~10x a sqrt, and the ground truth and the
    liveness step ask this for every pair each tick. NaN, inf, overflow and underflow fall to
    hypot itself or give its answer."""
    s = x * x + y * y
    r2 = r * r
    if s > r2 * _HYP_HI:
        return True
    if s < r2 * _HYP_LO:
        return False
    return math.hypot(x, y) > r


@njit(cache=True)
def hypot_le(x: float, y: float, r: float) -> bool:
    """Exactly ``math.hypot(x, y) <= r`` (r >= 0): ``hypot_gt``'s test; False for NaN."""
    s = x * x + y * y
    r2 = r * r
    if s < r2 * _HYP_LO:
        return True
    if s > r2 * _HYP_HI:
        return False
    return math.hypot(x, y) <= r


@njit(cache=True)
def build_cells(
    pos: F64, radius: float
) -> tuple[NDArray[np.bool_], I64, float, float, float, int, int, int, I64, I64]:
    """The counting-sort cell list over the finite bodies of ``pos`` (M, 2): (finite (M,),
    non-finite indices, minx, miny, cell side, nx, ny, reach in cells, start (nx ny + 1,),
    members (M,)). Cells of side ``radius``, coarsened for very sparse fleets
    (``build_cells_into`` with arrays allocated here)."""
    m = pos.shape[0]
    finite = np.empty(m, np.bool_)
    bad = np.empty(m, np.int64)
    cid = np.empty(m, np.int64)
    start = np.empty(cells_capacity(m), np.int64)
    fill = np.empty(cells_capacity(m), np.int64)
    members = np.empty(m, np.int64)
    nbad, minx, miny, cell, nx, ny, reach = build_cells_into(
        pos, radius, finite, bad, cid, start, fill, members
    )
    return finite, bad[:nbad], minx, miny, cell, nx, ny, reach, start[: nx * ny + 1], members


@njit(cache=True)
def cells_capacity(m: int) -> int:
    """Length of ``start`` (and ``fill``) that ``build_cells_into`` needs for m bodies at most:
    the grid is coarsened to nx ny <= 4 m + 64 cells."""
    return 4 * m + 65


@njit(cache=True)
def build_cells_into(
    pos: F64, radius: float, finite: NDArray[np.bool_], bad: I64, cid: I64, start: I64,
    fill: I64, members: I64,
) -> tuple[int, float, float, float, int, int, int]:  # fmt: skip
    """``build_cells`` into the caller's arrays (length >= M; ``start``, ``fill`` >=
    ``cells_capacity(M)``), allocating nothing: returns (number of non-finite bodies, listed
    in bad[:nbad], minx, miny, cell side, nx, ny, reach); start[: nx ny + 1] the cell starts."""
    m = pos.shape[0]
    nbad = 0
    minx, miny = math.inf, math.inf
    maxx, maxy = -math.inf, -math.inf
    for j in range(m):
        x, y = pos[j, 0], pos[j, 1]
        finite[j] = math.isfinite(x) and math.isfinite(y)
        if finite[j]:
            minx, miny = min(minx, x), min(miny, y)
            maxx, maxy = max(maxx, x), max(maxy, y)
        else:
            bad[nbad] = j
            nbad += 1
    if minx > maxx:  # no finite body
        minx = miny = maxx = maxy = 0.0
    cell = radius
    nx = int((maxx - minx) / cell) + 1
    ny = int((maxy - miny) / cell) + 1
    # Sparse fleets: coarsen cells so the dense grid stays O(m) (still correct: the r2 test;
    # cleared and summed every tick, so its size is most of the search at small m).
    while nx * ny > 4 * m + 64:
        cell *= 2.0
        nx = int((maxx - minx) / cell) + 1
        ny = int((maxy - miny) / cell) + 1
    reach = math.ceil(radius / cell)
    nc = nx * ny
    for c in range(nc + 1):
        start[c] = 0
    for j in range(m):
        cid[j] = -1
        if finite[j]:
            c = int((pos[j, 0] - minx) / cell) * ny + int((pos[j, 1] - miny) / cell)
            cid[j] = c
            start[c + 1] += 1
    for c in range(nc):
        start[c + 1] += start[c]
    for c in range(nc):
        fill[c] = start[c]
    for j in range(m):
        if cid[j] >= 0:
            members[fill[cid[j]]] = j
            fill[cid[j]] += 1
    return nbad, minx, miny, cell, nx, ny, reach


@njit(cache=True, inline="always")  # inlined: no per-call array refcounting
def query_cells(
    pos: F64,
    q: int,
    radius: float,
    exclude_self: bool,
    finite: NDArray[np.bool_],
    bad: I64,
    minx: float,
    miny: float,
    cell: float,
    nx: int,
    ny: int,
    reach: int,
    start: I64,
    members: I64,
    out: I64,
) -> int:
    """The bodies within ``radius`` of body ``q`` (itself excluded if asked), in cell order, then
    every non-finite body (listed for every query, D8), written to ``out`` as far as it holds;
    returns how many there are (> out.size: ``out`` was too short). A non-finite query lists
    nothing."""
    count = 0
    if not finite[q]:
        return 0
    cap = out.shape[0]
    r2 = radius * radius
    qx, qy = pos[q, 0], pos[q, 1]
    gx = int((qx - minx) / cell)
    gy = int((qy - miny) / cell)
    iy0, iy1 = max(gy - reach, 0), min(gy + reach, ny - 1)
    for ix in range(max(gx - reach, 0), min(gx + reach, nx - 1) + 1):
        # cells ix ny + iy0 .. ix ny + iy1 are consecutive in members: one range, in cell order
        for t in range(start[ix * ny + iy0], start[ix * ny + iy1 + 1]):
            j = members[t]
            if exclude_self and j == q:
                continue
            ddx, ddy = pos[j, 0] - qx, pos[j, 1] - qy
            if ddx * ddx + ddy * ddy > r2:
                continue
            if count < cap:
                out[count] = j
            count += 1
    for j in bad:
        if count < cap:
            out[count] = j
        count += 1
    return count


@njit(cache=True)
def _search(pos: F64, queries: I64, radius: float, exclude_self: bool) -> I64:
    """Counting-sort cell list over the finite bodies (``build_cells``, ``query_cells``);
    non-finite bodies are listed for every query (the law then brakes, D8: never silently
    dropped). A non-finite query lists nothing (the law brakes on its own state anyway)."""
    n = queries.shape[0]
    finite, bad, minx, miny, cell, nx, ny, reach, start, members = build_cells(pos, radius)
    counts = np.zeros(n, np.int64)
    none = np.empty(0, np.int64)
    kmax = 0
    for i in range(n):
        counts[i] = query_cells(
            pos, queries[i], radius, exclude_self, finite, bad, minx, miny, cell, nx, ny,
            reach, start, members, none,
        )  # fmt: skip
        kmax = max(kmax, counts[i])
    out = -np.ones((n, kmax), np.int64)
    for i in range(n):
        query_cells(
            pos, queries[i], radius, exclude_self, finite, bad, minx, miny, cell, nx, ny,
            reach, start, members, out[i],
        )  # fmt: skip
    return out


def find_neighbours(pos_m: F64, queries: I64, radius_m: float, exclude_self: bool = True) -> I64:
    """Indices (N, K) into pos_m of the bodies within radius_m of each pos_m[queries[i]];
    -1 pads. K is the largest count found."""
    p = np.ascontiguousarray(pos_m, dtype=np.float64)
    q = np.ascontiguousarray(queries, dtype=np.int64)
    if p.shape[0] == 0 or q.shape[0] == 0:
        return np.zeros((q.shape[0], 0), np.int64)
    return np.asarray(_search(p, q, float(radius_m), exclude_self), np.int64)


@njit(cache=True)
def _gather(pos: F64, vel: F64, idx: I64, out_p: F64, out_v: F64, mask: NDArray[np.bool_]) -> None:
    for i in range(idx.shape[0]):
        for k in range(idx.shape[1]):
            j = idx[i, k]
            mask[i, k] = j >= 0
            jj = j if j >= 0 else 0
            out_p[i, k, 0] = pos[jj, 0]
            out_p[i, k, 1] = pos[jj, 1]
            out_v[i, k, 0] = vel[jj, 0]
            out_v[i, k, 1] = vel[jj, 1]


def gather(pos_m: F64, vel_mps: F64, idx: I64) -> Neighbours:
    """Neighbours(pos, vel, mask) from padded indices (N, K) into pos_m/vel_mps (M, 2)."""
    n, k = idx.shape
    out_p = np.empty((n, k, 2))
    out_v = np.empty((n, k, 2))
    mask = np.empty((n, k), np.bool_)
    if pos_m.shape[0]:
        _gather(
            np.ascontiguousarray(pos_m, np.float64),
            np.ascontiguousarray(vel_mps, np.float64),
            idx,
            out_p,
            out_v,
            mask,
        )
    else:
        mask[:] = False
    return Neighbours(out_p, out_v, mask)


@njit(cache=True)
def _closest_pair(pos: F64, radius: float, first: int) -> tuple[float, int, int]:
    finite, bad, minx, miny, cell, nx, ny, reach, start, members = build_cells(pos, radius)
    best, bi, bj = math.inf, -1, -1
    buf = np.empty(max(pos.shape[0], 1), np.int64)
    for q in range(min(first, pos.shape[0])):
        c = query_cells(
            pos, q, radius, True, finite, bad, minx, miny, cell, nx, ny, reach, start,
            members, buf,
        )  # fmt: skip
        for t in range(c):
            j = buf[t]
            if j <= q or not finite[j]:
                continue
            d = math.hypot(pos[q, 0] - pos[j, 0], pos[q, 1] - pos[j, 1])
            if d < best or (d == best and (q < bi or (q == bi and j < bj))):
                best, bi, bj = d, q, j
    return best, bi, bj


def closest_pair(pos_m: F64, within_m: float, first: int | None = None) -> tuple[float, int, int]:
    """The closest pair (distance [m], i, j), i < j, among those no farther apart than about
    ``within_m`` (every pair <= within_m is searched; a farther one may be returned or not),
    ties to the smallest (i, j); with ``first``, only pairs with i < first. (inf, -1, -1) if
    there is none. The cell list: O(N x local density), not O(N^2). Finite positions only."""
    p = np.ascontiguousarray(pos_m, dtype=np.float64).reshape(-1, 2)
    if p.shape[0] < 2 or not within_m > 0.0:
        return math.inf, -1, -1
    r = float(within_m) * (1.0 + 1e-9) + 1e-9  # the squared-distance test must not lose one
    d, i, j = _closest_pair(p, r, p.shape[0] if first is None else int(first))
    return float(d), int(i), int(j)


@njit(cache=True)
def _closest_between(a: F64, b: F64, radius: float) -> float:
    m = b.shape[0]
    both = np.empty((m + a.shape[0], 2))
    both[:m] = b
    both[m:] = a
    finite, bad, minx, miny, cell, nx, ny, reach, start, members = build_cells(both, radius)
    best = math.inf
    buf = np.empty(both.shape[0], np.int64)
    for q in range(m, both.shape[0]):
        c = query_cells(
            both, q, radius, True, finite, bad, minx, miny, cell, nx, ny, reach, start,
            members, buf,
        )  # fmt: skip
        for t in range(c):
            j = buf[t]
            if j >= m:
                continue
            dx, dy = both[j, 0] - both[q, 0], both[j, 1] - both[q, 1]
            best = min(best, math.sqrt(dx * dx + dy * dy))
    return best


def closest_between(a_m: F64, b_m: F64, within_m: float) -> float:
    """Smallest distance [m] between a point of ``a_m`` and one of ``b_m`` (each (K, 2)), over
    the pairs no farther apart than about ``within_m`` (inf if none); the cell list."""
    a = np.ascontiguousarray(a_m, dtype=np.float64).reshape(-1, 2)
    b = np.ascontiguousarray(b_m, dtype=np.float64).reshape(-1, 2)
    if a.shape[0] == 0 or b.shape[0] == 0 or not within_m > 0.0:
        return math.inf
    return float(_closest_between(a, b, float(within_m) * (1.0 + 1e-9) + 1e-9))
