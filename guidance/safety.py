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
step), a_b = ``brake_fraction`` x accel_max the deceleration the barrier budgets for, eps_v the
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

from .params import LawParams, derive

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
def closing_deadband(
    J: float, d_hat: float, den: float, d_s: float, d_r: float, band_mps: float
) -> float:
    """D19: J = r_ji . u_js of eq. (41) with radial speeds |J|/d_hat up to the band removed
    (J shrunk toward 0), except for a neighbour behind that closes in (J > 0, den >= 0: the
    agent flees it, keep the paper's anticipation). The band ramps linearly from 0 at d_s to
    band_mps at d_r and stays there up to R_c, so eq. (41) is the paper's at and inside d_s
    (Thms 5/7 hold there unchanged) and J stays continuous in d_hat.

    Why: a resting neighbour sensed with a velocity bias |b| <= eps_s looks closing (J > 0) or
    receding (J < 0). Ahead (den < 0) and closing, eq. (41) gives v_j < 0 and eq. (40) stops the
    agent short of it; receding with den -> 0+, v_j = eps_i J / den -> -inf reverses it: speed
    standstills and chatter Lemma 1 does not exclude (it rules out F = 0, not s = 0). Only the
    part of the radial speed that is certain under the sensing bound counts; a real approach
    faster than the band still counts by its excess; the barrier (S1) keeps the worst case."""
    if d_hat <= d_s or J == 0.0 or (J > 0.0 and den >= 0.0):
        return J
    ramp = 1.0 if d_r <= d_s else min((d_hat - d_s) / (d_r - d_s), 1.0)
    band = ramp * band_mps * d_hat
    if J > 0.0:
        return max(J - band, 0.0)
    return min(J + band, 0.0)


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


# ---------------------------------------------------------------------------------------------
# Conditions the product can keep (docs/safety.md S1-S6): formulas shared by
# ``sim_bridge.scenario.check_assumptions`` and the service's config check.
# ---------------------------------------------------------------------------------------------


def stopping_distance_m(closing_mps: float, p: LawParams) -> float:
    """Distance the barrier needs beyond D_f to stop a closing speed: c^2/(2 a_b) plus what one
    held control period loses, dt (c + eps_s) + a_max dt^2 / 2 (S2)."""
    c = max(closing_mps, 0.0)
    dt = 1.0 / p.control_rate_hz
    return (
        c * c / (2.0 * (p.brake_fraction * p.accel_max))
        + dt * (c + p.eps_s)
        + 0.5 * p.accel_max * dt * dt
    )


def start_closing_mps(p: LawParams, other_speed_mps: float | None = None) -> float:
    """Closing speed the barrier must allow at t = 0 (S3). Agents start at rest in the air: the
    estimate moves with w_av; a class-A neighbour moves with w_av +- delta_w (relative: delta_w),
    a class-B body with ``other_speed_mps`` (relative: <= |v_B| + |w_av|). The sensed velocity
    adds eps_s, the barrier's worst case (S1) another eps_s."""
    w_av = math.hypot(*p.w_av_vec)
    rel = p.delta_w if other_speed_mps is None else other_speed_mps + w_av
    return rel + 2.0 * p.eps_s


def start_distance_min_m(p: LawParams, other_speed_mps: float | None = None) -> float:
    """Smallest true start distance for which the barrier (S1) holds at t = 0 (S3):
    eps_s + D_f + stopping_distance(start closing)."""
    D_f = p.d_m + p.eps_s + p.delta_e
    return p.eps_s + D_f + stopping_distance_m(start_closing_mps(p, other_speed_mps), p)


def flee_speed_mps(p: LawParams) -> float:
    """Ground speed the velocity limit leaves in any direction: velocity_max - |w_av| (S4)."""
    return p.velocity_max - math.hypot(*p.w_av_vec)


def law_conditions(
    p: LawParams,
    obstacle_speed_mps: float = 0.0,
    obstacle_accel_mps2: float = 0.0,
) -> list[tuple[str, str]]:
    """The scenario-independent product conditions that ``p`` breaks, as (name, detail).

    S1: Thm 5 (d_s >= d_m + r_e + delta_e + eps_s); S4: class-B speed vs the flee speed;
    S5: class-B acceleration vs the barrier's reserve accel_max (1 - brake_fraction);
    S6: the filter is on (without it none of S1-S5 is enough in the product)."""
    out: list[tuple[str, str]] = []
    d = derive(p)
    if p.d_s < d.d_s_lower - 1e-9:
        out.append(
            (
                "S1 (Thm 5 safe distance)",
                f"d_s = {p.d_s:g} m < d_m + r_e + delta_e + eps_s = {d.d_s_lower:.3f} m "
                f"(short by {d.d_s_lower - p.d_s:.3f} m)",
            )
        )
    flee = flee_speed_mps(p)
    if obstacle_speed_mps + p.eps_s > flee + 1e-9:
        out.append(
            (
                "S4 (class-B speed)",
                f"class-B speed {obstacle_speed_mps:.2f} m/s + eps_s = {p.eps_s:g} m/s exceeds "
                f"the flee speed velocity_max - |w_av| = {flee:.2f} m/s "
                f"(by {obstacle_speed_mps + p.eps_s - flee:.2f} m/s)",
            )
        )
    reserve = p.accel_max * (1.0 - p.brake_fraction)
    if obstacle_accel_mps2 > reserve + 1e-9:
        what = (
            "unbounded (a corner)"
            if math.isinf(obstacle_accel_mps2)
            else f"{obstacle_accel_mps2:.3f} m/s^2"
        )
        out.append(
            (
                "S5 (class-B acceleration)",
                f"class-B acceleration {what} exceeds the barrier's reserve "
                f"accel_max (1 - brake_fraction) = {reserve:g} m/s^2",
            )
        )
    if not p.safety_filter:
        out.append(
            (
                "S6 (safety filter)",
                "law.safety_filter is false: the paper's law alone does not keep d_m with "
                "sampling, limits and biased sensing (docs/safety.md)",
            )
        )
    return out


class GuaranteeMonitor:
    """Whether the separation guarantee applies to one vehicle's flight, for its status
    (docs/safety.md, "Outside the conditions"): "applies", or "does not apply: <condition>
    <numbers>; ...". Config-level: ``law_conditions(p, ...)`` (S1, S4-S6 with the class-B bounds
    given). At engage (first active tick): S3 on the *sensed* nearest distance, which must be
    >= D_f + stopping distance of the start closing speed between two agents (the class-A
    threshold: a class-B body needs more, see ``start_distance_min_m``). In flight: a sensed
    distance below D_f (the barrier's floor) is reported, latched until the next engage. Pure;
    ``update`` once per tick."""

    def __init__(
        self, p: LawParams, obstacle_speed_mps: float = 0.0, obstacle_accel_mps2: float = 0.0
    ) -> None:
        self.p = p
        self.static = [
            f"{name}: {detail}"
            for name, detail in law_conditions(p, obstacle_speed_mps, obstacle_accel_mps2)
        ]
        self.D_f = p.d_m + p.eps_s + p.delta_e
        self.engage_m = start_distance_min_m(p) - p.eps_s  # sensed, two agents
        self.at_engage: str | None = None
        self.in_flight: str | None = None
        self._active = False

    def update(self, active: bool, nearest_m: float, t_s: float) -> None:
        if active and not self._active:
            self.at_engage = self.in_flight = None
            if nearest_m < self.engage_m:
                self.at_engage = (
                    f"S3 (start distance): nearest neighbour at {nearest_m:.2f} m (sensed) at "
                    f"engage (t = {t_s:.2f} s) < {self.engage_m:.2f} m = D_f + stopping distance "
                    "of the start closing speed"
                )
        elif active and self.in_flight is None and nearest_m < self.D_f:
            self.in_flight = (
                f"barrier floor: sensed distance {nearest_m:.2f} m < D_f = {self.D_f:.2f} m "
                f"at t = {t_s:.2f} s"
            )
        self._active = active

    @property
    def text(self) -> str:
        parts = [*self.static, *(x for x in (self.at_engage, self.in_flight) if x)]
        return "does not apply: " + "; ".join(parts) if parts else "applies"
