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


@njit(cache=True)
def _search(pos: F64, queries: I64, radius: float, exclude_self: bool) -> I64:
    """Counting-sort cell list over the finite bodies; non-finite bodies are listed for every
    query (the law then brakes, D8: never silently dropped). A non-finite query lists nothing
    (the law brakes on its own state anyway)."""
    m = pos.shape[0]
    n = queries.shape[0]
    finite = np.empty(m, np.bool_)
    bad = []
    minx, miny = math.inf, math.inf
    maxx, maxy = -math.inf, -math.inf
    for j in range(m):
        x, y = pos[j, 0], pos[j, 1]
        finite[j] = math.isfinite(x) and math.isfinite(y)
        if finite[j]:
            minx, miny = min(minx, x), min(miny, y)
            maxx, maxy = max(maxx, x), max(maxy, y)
        else:
            bad.append(j)
    if minx > maxx:  # no finite body
        minx = miny = maxx = maxy = 0.0
    cell = radius
    nx = int((maxx - minx) / cell) + 1
    ny = int((maxy - miny) / cell) + 1
    # Very sparse fleets: coarsen cells so the dense grid stays small (still correct, r2 test).
    while nx * ny > 4 * m + 1024:
        cell *= 2.0
        nx = int((maxx - minx) / cell) + 1
        ny = int((maxy - miny) / cell) + 1
    reach = math.ceil(radius / cell)
    cid = np.full(m, -1, np.int64)
    start = np.zeros(nx * ny + 1, np.int64)
    for j in range(m):
        if finite[j]:
            c = int((pos[j, 0] - minx) / cell) * ny + int((pos[j, 1] - miny) / cell)
            cid[j] = c
            start[c + 1] += 1
    for c in range(nx * ny):
        start[c + 1] += start[c]
    fill = start[:-1].copy()
    members = np.empty(m, np.int64)
    for j in range(m):
        if cid[j] >= 0:
            members[fill[cid[j]]] = j
            fill[cid[j]] += 1
    r2 = radius * radius
    counts = np.zeros(n, np.int64)
    out = np.empty((0, 0), np.int64)
    for pass_ in range(2):
        if pass_ == 1:
            kmax = 0
            for i in range(n):
                kmax = max(kmax, counts[i])
            out = -np.ones((n, kmax), np.int64)
            counts[:] = 0
        for i in range(n):
            q = queries[i]
            if not finite[q]:
                continue
            qx, qy = pos[q, 0], pos[q, 1]
            gx = int((qx - minx) / cell)
            gy = int((qy - miny) / cell)
            for ix in range(max(gx - reach, 0), min(gx + reach, nx - 1) + 1):
                for iy in range(max(gy - reach, 0), min(gy + reach, ny - 1) + 1):
                    c = ix * ny + iy
                    for t in range(start[c], start[c + 1]):
                        j = members[t]
                        if exclude_self and j == q:
                            continue
                        ddx, ddy = pos[j, 0] - qx, pos[j, 1] - qy
                        if ddx * ddx + ddy * ddy > r2:
                            continue
                        if pass_ == 1:
                            out[i, counts[i]] = j
                        counts[i] += 1
            for j in bad:
                if pass_ == 1:
                    out[i, counts[i]] = j
                counts[i] += 1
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
