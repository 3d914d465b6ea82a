"""The numeric middle of ``NeighbourTable.snapshot``: the staleness rule over the bodies held.

One compiled pass (``classify``) over the table's rows replaces ~40 small numpy operations per
tick; ``classify_numpy`` is the same rule written with numpy, the readable reference, and
tests/test_service_ingest.py holds the two to the same output bit for bit. The rule
(neighbours.py's docstring):

    age = max(now - stamp_s, now - received_at, 0)
    live (age <= hold_s): extrapolated with its velocity over age; stale (age > stale_s) also
        moved toward us by min((age - stale_s) x v_max, its distance): the nearest point of its
        uncertainty disc; kept if then within R_c
    lost (hold_s < age <= forget_s): near if |r - p_last| - age x v_max <= R_c
    forgotten: age > forget_s

Rows are (north, east, vn, ve, stamp_s, received_at, seq, held); a held row (KIND_HELD,
"Leaving the fleet") has age 0. Returns (keep, p, v, lost_near,
forget, nearest, nearest_m, n_stale, max_age_s): keep / lost_near / forget are row indices in
order, p and v the kept bodies' (K, 2) position and velocity, nearest the live body nearest
after the staleness pull (-1 if none) and its distance.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
Classified = tuple[I64, F64, F64, I64, I64, int, float, int, float]


@njit(cache=True)
def classify(
    raw: F64,
    now_s: float,
    sx: float,
    sy: float,
    stale_s: float,
    hold_s: float,
    forget_s: float,
    v_max: float,
    R_c: float,
) -> tuple[I64, F64, F64, I64, I64, int, float, int, float]:
    n = raw.shape[0]
    keep = np.empty(n, np.int64)
    lost_near = np.empty(n, np.int64)
    forget = np.empty(n, np.int64)
    px_all = np.empty(n)
    py_all = np.empty(n)
    nk = nl = nf = n_stale = 0
    nearest, nearest_m = -1, math.inf
    max_age = -math.inf
    for i in range(n):
        age = max(max(now_s - raw[i, 4], now_s - raw[i, 5]), 0.0)
        if raw.shape[1] > 7 and raw[i, 7] > 0.0:
            age = 0.0  # held (KIND_HELD): stationary where it said, its silence explained
        max_age = max(max_age, age)
        if age > forget_s:
            forget[nf] = i
            nf += 1
        if age > hold_s:
            if age <= forget_s:
                d_last = math.hypot(sx - raw[i, 0], sy - raw[i, 1])
                if d_last - age * v_max <= R_c:
                    lost_near[nl] = i
                    nl += 1
            continue
        px = raw[i, 0] + raw[i, 2] * age
        py = raw[i, 1] + raw[i, 3] * age
        dx, dy = sx - px, sy - py
        d = math.hypot(dx, dy)
        grow = 0.0
        if age > stale_s:
            n_stale += 1
            grow = min((age - stale_s) * v_max, d)
        unit = 1.0 / d if d > 0.0 else 0.0
        px = px + dx * unit * grow
        py = py + dy * unit * grow
        d = d - grow
        if nearest < 0 or d < nearest_m:  # the first of equals, as argmin
            nearest, nearest_m = i, d
        if d <= R_c:
            px_all[nk] = px
            py_all[nk] = py
            keep[nk] = i
            nk += 1
    p = np.empty((nk, 2))
    v = np.empty((nk, 2))
    for j in range(nk):
        p[j, 0] = px_all[j]
        p[j, 1] = py_all[j]
        v[j, 0] = raw[keep[j], 2]
        v[j, 1] = raw[keep[j], 3]
    return keep[:nk], p, v, lost_near[:nl], forget[:nf], nearest, nearest_m, n_stale, max_age


def classify_numpy(
    raw: F64,
    now_s: float,
    sx: float,
    sy: float,
    stale_s: float,
    hold_s: float,
    forget_s: float,
    v_max: float,
    R_c: float,
) -> Classified:
    """The reference: ``classify`` in numpy (what ``snapshot`` computed before)."""
    age = np.maximum(np.maximum(now_s - raw[:, 4], now_s - raw[:, 5]), 0.0)
    if raw.shape[1] > 7:
        age[raw[:, 7] > 0.0] = 0.0  # held: stationary where it said
    live = age <= hold_s
    lost = (age > hold_s) & (age <= forget_s)
    d_last = np.hypot(sx - raw[:, 0], sy - raw[:, 1])
    lost_near = np.flatnonzero(lost & (d_last - age * v_max <= R_c))
    px = raw[:, 0] + raw[:, 2] * age
    py = raw[:, 1] + raw[:, 3] * age
    dx, dy = sx - px, sy - py
    d = np.hypot(dx, dy)
    stale = live & (age > stale_s)
    grow = np.where(stale, np.minimum((age - stale_s) * v_max, d), 0.0)
    unit = np.where(d > 0.0, 1.0 / np.where(d > 0.0, d, 1.0), 0.0)
    px = px + dx * unit * grow
    py = py + dy * unit * grow
    d = d - grow
    nearest, nearest_m = -1, math.inf
    if live.any():
        nearest = int(np.argmin(np.where(live, d, np.inf)))
        nearest_m = float(d[nearest])
    keep = np.flatnonzero(live & (d <= R_c))
    p = np.stack([px[keep], py[keep]], axis=1).reshape(len(keep), 2)
    v = raw[keep][:, 2:4].reshape(len(keep), 2)
    forget = np.flatnonzero(age > forget_s)
    return (keep, p, v, lost_near, forget, nearest, nearest_m, int(stale.sum()),
            float(age.max()))  # fmt: skip
