"""Last-resort safety filter for the paper's law (issue 10; docs/safety.md, decisions D18-D20).

The paper's proof (Thms 5, 7) holds in continuous time, with unbounded acceleration, one binding
neighbour and bounded-error sensing. The product runs at a fixed control period with speed and
acceleration limits, a soft-min over several neighbours, biased sensing and an observer
transient. This module adds, after the paper's u_hat_id, a discrete-time barrier on the
*estimated* distance to every sensed neighbour that

- never acts when the paper's desired velocity and the current velocity already keep every
  barrier (then the law's output is the paper's, bit for bit), and
- otherwise replaces the desired velocity by the closest one (Euclidean) that keeps every
  barrier and the velocity limit, and asks for maximal-effort tracking (braking priority).

Barrier (per sensed neighbour j, estimated distance d_hat = |r_hat_i - r_js|, unit
p = (r_hat_i - r_js)/d_hat): with v the rate of the estimate (ground velocity),

    p . v >= p . u_js + eps_v - sqrt(2 a_b h),   h = max(d_hat - D_f - m_dt, 0)      (S1)

where D_f = d_m + eps_s + delta_e (so d_hat >= D_f gives a true distance >= d_m, Thm 5's first
step), a_b = ``brake_accel`` < accel_max the deceleration the barrier budgets for, eps_v the
bound on the sensed velocity error and m_dt = dt (|v_c - u_js| + eps_v) + a_max dt^2 / 2 the
distance one held control period can lose. (S1) lets the pair close no faster than a speed it
can still brake from at a_b before d_hat reaches D_f: the stopping-distance barrier of a
double integrator with bounded acceleration.

The velocity set is the disc |v - c_0| <= velocity_max with c_0 = k_3 e|e|^(alpha_1-1) + w_av
(so u_hat_id = v - c_0 stays within velocity_max). The projection onto (half-planes) x (disc)
is a 2-D convex QP solved exactly by enumerating its candidate optima (one or two active
constraints). When no velocity keeps every barrier (outside the conditions, e.g. a start inside
d_s), the filter takes the velocity in the disc that maximises the smallest slack: it separates
as fast as the limits allow, and says so (mode INFEASIBLE).

Pure numba; the same code runs in the simulator and the service (called from ``guidance.law``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]

MODE_NONE = 0  # the paper's law keeps every barrier: nothing changed
MODE_BRAKE = 1  # desired velocity safe, current velocity not: maximal-effort tracking only
MODE_PROJECT = 2  # desired velocity replaced by the closest safe one
MODE_INFEASIBLE = 3  # no velocity keeps every barrier: best effort (max smallest slack)

_TOL = 1e-9
_N_ANGLES = 72


@njit(cache=True)
def barrier_offset(
    d_hat: float,
    closing_now: float,
    D_f: float,
    brake_accel: float,
    accel_max: float,
    eps_v: float,
    dt: float,
) -> float:
    """sqrt(2 a_b h) of (S1): the closing speed still allowed at estimated distance d_hat."""
    m_dt = dt * (max(closing_now, 0.0) + eps_v) + 0.5 * accel_max * dt * dt
    h = d_hat - D_f - m_dt
    if h <= 0.0:
        return 0.0
    return math.sqrt(2.0 * brake_accel * h)


@njit(cache=True)
def _slack_min(vx: float, vy: float, px: F64, py: F64, b: F64, n: int) -> float:
    s = math.inf
    for k in range(n):
        v = px[k] * vx + py[k] * vy - b[k]
        if v < s:
            s = v
    return s


@njit(cache=True)
def _in_disc(vx: float, vy: float, cx: float, cy: float, vmax: float) -> bool:
    return math.hypot(vx - cx, vy - cy) <= vmax * (1.0 + 1e-12) + 1e-12


@njit(cache=True)
def _consider(
    vdx: float,
    vdy: float,
    px: F64,
    py: F64,
    b: F64,
    n: int,
    cx: float,
    cy: float,
    vmax: float,
    x: float,
    y: float,
    best: float,
    bx: float,
    by: float,
) -> tuple[float, float, float, bool]:
    """Keep candidate (x, y) if feasible and closer to v_d than the best so far."""
    if not _in_disc(x, y, cx, cy, vmax):
        return best, bx, by, False
    if _slack_min(x, y, px, py, b, n) < -_TOL:
        return best, bx, by, False
    dist = (x - vdx) ** 2 + (y - vdy) ** 2
    if dist < best:
        return dist, x, y, True
    return best, bx, by, True


@njit(cache=True)
def project(
    vdx: float,
    vdy: float,
    px: F64,
    py: F64,
    b: F64,
    n: int,
    cx: float,
    cy: float,
    vmax: float,
) -> tuple[float, float, bool]:
    """argmin |v - v_d| s.t. p_k . v >= b_k (k < n), |v - c| <= vmax; (vx, vy, feasible).

    Exact for this 2-D convex QP: the optimum has one or two active constraints, so it is among
    the projections onto one constraint and the intersections of two. Infeasible: the velocity
    in the disc maximising the smallest slack (sampled on the circle, and the p_k directions).
    """
    best = math.inf
    bx, by = 0.0, 0.0
    found = False

    # the disc alone
    dx, dy = vdx - cx, vdy - cy
    dn = math.hypot(dx, dy)
    if dn > vmax:
        best, bx, by, ok = _consider(
            vdx,
            vdy,
            px,
            py,
            b,
            n,
            cx,
            cy,
            vmax,
            cx + vmax * dx / dn,
            cy + vmax * dy / dn,
            best,
            bx,
            by,
        )
        found = found or ok
    else:
        best, bx, by, ok = _consider(vdx, vdy, px, py, b, n, cx, cy, vmax, vdx, vdy, best, bx, by)
        found = found or ok
    for k in range(n):
        # one half-plane active: projection onto its line
        g = b[k] - (px[k] * vdx + py[k] * vdy)
        x, y = vdx + g * px[k], vdy + g * py[k]
        best, bx, by, ok = _consider(vdx, vdy, px, py, b, n, cx, cy, vmax, x, y, best, bx, by)
        found = found or ok
        # half-plane and disc active: line p.v = b meets the circle |v - c| = vmax
        t0 = b[k] - (px[k] * cx + py[k] * cy)  # p.(v - c) = t0 on the line
        if abs(t0) <= vmax:
            w = math.sqrt(max(vmax * vmax - t0 * t0, 0.0))
            for sgn in (-1.0, 1.0):
                x = cx + t0 * px[k] - sgn * w * py[k]
                y = cy + t0 * py[k] + sgn * w * px[k]
                best, bx, by, ok = _consider(
                    vdx, vdy, px, py, b, n, cx, cy, vmax, x, y, best, bx, by
                )
                found = found or ok
        # two half-planes active: intersection of their lines
        for m in range(k + 1, n):
            det = px[k] * py[m] - py[k] * px[m]
            if abs(det) < 1e-12:
                continue
            x = (b[k] * py[m] - py[k] * b[m]) / det
            y = (px[k] * b[m] - b[k] * px[m]) / det
            best, bx, by, ok = _consider(vdx, vdy, px, py, b, n, cx, cy, vmax, x, y, best, bx, by)
            found = found or ok
    if found:
        return bx, by, True
    # infeasible: maximise the smallest slack over the disc (best effort)
    top = -math.inf
    for a in range(_N_ANGLES):
        ang = 2.0 * math.pi * a / _N_ANGLES
        x, y = cx + vmax * math.cos(ang), cy + vmax * math.sin(ang)
        s = _slack_min(x, y, px, py, b, n)
        if s > top:
            top, bx, by = s, x, y
    for k in range(n):
        x, y = cx + vmax * px[k], cy + vmax * py[k]
        s = _slack_min(x, y, px, py, b, n)
        if s > top:
            top, bx, by = s, x, y
    return bx, by, False


@njit(cache=True)
def safety_filter(
    rx: float,
    ry: float,
    vdx: float,
    vdy: float,
    vcx: float,
    vcy: float,
    cx: float,
    cy: float,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: NDArray[np.bool_],
    i: int,
    D_f: float,
    brake_accel: float,
    accel_max: float,
    eps_v: float,
    vmax: float,
    R_c: float,
    dt: float,
    px: F64,
    py: F64,
    b: F64,
) -> tuple[float, float, int]:
    """The filtered rate of the estimate (vx, vy) and the mode (MODE_*).

    r = r_hat_i; v_d the paper's desired rate (u_hat_id + c); v_c the current rate
    (u_hat + c); c = k_3 e|e|^(alpha_1-1) + w_av the centre of the velocity disc. Neighbours as
    the law sees them (slot k of row i; only d_hat <= R_c). px, py, b: scratch of length >= K.
    """
    n = 0
    K = nbr_pos.shape[1]
    for k in range(K):
        if not nbr_mask[i, k]:
            continue
        jx, jy = rx - nbr_pos[i, k, 0], ry - nbr_pos[i, k, 1]
        d = math.sqrt(jx * jx + jy * jy)
        if d > R_c:
            continue
        if d > 1e-9:
            ux, uy = jx / d, jy / d
        else:
            ux, uy = 1.0, 0.0  # coincident: any fixed direction (D7 picks the flight one)
        wx, wy = nbr_vel[i, k, 0], nbr_vel[i, k, 1]
        closing = -(ux * (vcx - wx) + uy * (vcy - wy))
        allow = barrier_offset(d, closing, D_f, brake_accel, accel_max, eps_v, dt)
        px[n] = ux
        py[n] = uy
        b[n] = ux * wx + uy * wy + eps_v - allow
        n += 1
    if n == 0:
        return vdx, vdy, MODE_NONE
    desired_ok = _slack_min(vdx, vdy, px, py, b, n) >= 0.0
    current_ok = _slack_min(vcx, vcy, px, py, b, n) >= 0.0
    if desired_ok and current_ok:
        return vdx, vdy, MODE_NONE
    if desired_ok:
        return vdx, vdy, MODE_BRAKE
    x, y, feasible = project(vdx, vdy, px, py, b, n, cx, cy, vmax)
    return x, y, MODE_PROJECT if feasible else MODE_INFEASIBLE


@njit(cache=True)
def track_accel(
    ux: float,
    uy: float,
    uidx: float,
    uidy: float,
    g2x: float,
    g2y: float,
    track_s: float,
    accel_max: float,
) -> tuple[float, float]:
    """Maximal-effort tracking when the filter acts (braking priority): the velocity error is
    removed in track_s (>= one control period), minus the observer term of eq. (27), clipped."""
    ax = -(ux - uidx) / track_s - g2x
    ay = -(uy - uidy) / track_s - g2y
    n = math.hypot(ax, ay)
    if n > accel_max:
        ax *= accel_max / n
        ay *= accel_max / n
    return ax, ay
