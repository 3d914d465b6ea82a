"""The paper's robust, distributed law (eqs. 3-7, 14a, 22, 24-27, 39-41), vectorised.

One implementation serves the per-vehicle service (N = 1) and the batch simulator (a fleet):
``make_law(params)`` binds the parameters once and returns a ``Law``; ``Law.__call__`` evaluates
the law for N agents, each with up to K sensed neighbours, in one JIT-compiled loop.

Per agent the loop runs the paper's three steps, each a small compiled function named for it:

1. ``direction_step``: the blended vector field and its direction n_i (eqs. 3-7), with
   ``goal_field``, ``blended_field`` and ``heading`` (the deadlock rule, D5);
2. ``speed_step``: the scalar speed s_i: the nominal speed (eq. 14a), the robust speed law
   ``speed_eq39`` (eqs. 39-41, default) or the cooperative ``speed_eq24`` (eqs. 23-26), the
   soft-min, the saturation (D1). A filter on s_i belongs at the end of ``speed_step``;
3. ``acceleration_step``: the desired velocity (eq. 22, ``desired_velocity``), its filtered
   derivative (D2, ``desired_velocity_rate``) and the acceleration (eq. 27, ``acceleration``).
   The setpoint (u_hat_id, a_i) is final where ``acceleration_step`` returns.

Before them the D8 guard (``input_flags``) sends non-finite input to ``brake``. The constants
are one numpy record read by name (``c.d_s``; ``guidance.constants``).

Shapes: agents ``(N, 2)``; neighbours ``(N, K, 2)`` with a validity mask ``(N, K)``. Frame: the
fleet frame, (x, y) = (north, east) in metres. No I/O, clock, logging or threads here.

Every singular point of docs/spec.md section 7 is decided where it is coded; ``docs/decisions.md``
(D1-D12) collects them. Status bits in ``LawOutput.flags`` say which guard acted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .constants import (  # ft_gain also for guidance.law's users (it lives with the constants)
    Constants,
    ConstantsArray,
    KernelConstants,
    ft_gain,
    load_constants,
    make_constants,
)
from .observer import observer_step
from .params import LawParams, derive
from .safety import (
    MODE_BRAKE,
    MODE_INFEASIBLE,
    MODE_NONE,
    MODE_PROJECT,
    closing_deadband,
    safety_filter,
    track_accel,
)

F64 = NDArray[np.float64]
B1 = NDArray[np.bool_]

_Fn = TypeVar("_Fn", bound=Callable[..., Any])


def njit_no_refcount(fn: _Fn) -> _Fn:
    """``@njit(cache=True)`` without numba's runtime (``_nrt=False``): no allocation inside, and
    no atomic reference counting of the arrays handed from function to function, which in a loop
    over agents was ~40 % of the law step and a quarter of the batch tick (perf: NRT_incref /
    NRT_decref). ``_nrt`` is numba's own (underscored) target option; a function that allocates
    fails to compile with it, loudly. For the hot loops, with the allocation in a caller."""
    jit: Any = njit
    return cast("_Fn", jit(cache=True, _nrt=False)(fn))


# Status bits (LawOutput.flags). OK is 0.
FLAG_NONFINITE_SELF = 1  # own estimate/error/goal not finite: brake (D8)
FLAG_NONFINITE_NEIGHBOUR = 2  # a valid neighbour slot not finite: brake (D8)
FLAG_SPEED_SATURATED = 4  # |s_i| clipped to speed_max (D1)
FLAG_VELOCITY_SATURATED = 8  # |u_hat_id| clipped to velocity_max (D1)
FLAG_ACCEL_SATURATED = 16  # |a_i| clipped to accel_max (D1)
FLAG_DEN_FLOORED = 32  # |r_ji . n_i| floored (D4)
FLAG_DEADLOCK_RULE = 64  # |F| ~ 0: direction from rule (7) (D5)
FLAG_AT_GOAL = 128  # |r - r_g| <= goal_eps (D6)
FLAG_COINCIDENT = 256  # a neighbour within coincident_eps (D7)
FLAG_SAFETY_BRAKE = 512  # safety filter: current velocity breaks a barrier, fast tracking (D18)
FLAG_SAFETY_PROJECT = 1024  # safety filter: u_hat_id replaced by the closest safe one (D18)
FLAG_SAFETY_INFEASIBLE = 2048  # safety filter: no safe velocity, best effort (D18)
FLAG_BRAKE = FLAG_NONFINITE_SELF | FLAG_NONFINITE_NEIGHBOUR

FLAG_NAMES = {
    FLAG_NONFINITE_SELF: "nonfinite_self",
    FLAG_NONFINITE_NEIGHBOUR: "nonfinite_neighbour",
    FLAG_SPEED_SATURATED: "speed_saturated",
    FLAG_VELOCITY_SATURATED: "velocity_saturated",
    FLAG_ACCEL_SATURATED: "accel_saturated",
    FLAG_DEN_FLOORED: "den_floored",
    FLAG_DEADLOCK_RULE: "deadlock_rule",
    FLAG_AT_GOAL: "at_goal",
    FLAG_COINCIDENT: "coincident",
    FLAG_SAFETY_BRAKE: "safety_brake",
    FLAG_SAFETY_PROJECT: "safety_project",
    FLAG_SAFETY_INFEASIBLE: "safety_infeasible",
}


def flag_names(flags: int) -> list[str]:
    return [name for bit, name in FLAG_NAMES.items() if flags & bit]


# In the compiled functions below ``c`` is the constants (``guidance.constants``: a named tuple in
# the kernel, the record from Python), ``pos``, ``vel`` one agent's neighbour slots ``(K, 2)`` and
# ``mask`` their validity ``(K,)``. Vectors are (x, y) scalar pairs; functions that can raise a
# FLAG_* return it for the caller to OR in. Every one that takes ``c`` is inlined into the kernel
# before typing (``inline="always"``): the constants tuple then never keys a cached function,
# and the fleet step is ~20 % faster than with calls. The scalar helpers without ``c`` are left
# to LLVM's inliner (same speed, a second less to compile from cold).

# ---------------------------------------------------------------------------------------------
# Scalar building blocks (callable from Python too, which the tests do)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def bump(d: float, c: KernelConstants) -> float:
    """sigma(d) of eq. (5): 1 below d_r (and below d_m, D7), cubic on [d_r, R_c], 0 beyond R_c."""
    if d < c.d_r:
        return 1.0
    if d > c.R_c:
        return 0.0
    return ((c.bump_a * d + c.bump_b) * d + c.bump_c) * d + c.bump_d


@njit(cache=True, inline="always")
def nominal_speed(dist_goal: float, c: KernelConstants) -> float:
    """u_ic of eq. (14a): k_1 tanh(|r - r_g|) beyond R_1, k_2 |r - r_g|^alpha_r inside."""
    if dist_goal > c.R_1:
        return c.k_1 * math.tanh(dist_goal)
    if dist_goal <= 0.0:
        return 0.0
    return c.k_2 * math.pow(dist_goal, c.alpha_r)


@njit(cache=True)
def softmin_push(m: float, acc: float, v: float, mu: float) -> tuple[float, float]:
    """Streaming soft-min (eq. 39, D13): state (m, acc) with acc = sum exp(-mu (v_k - m)), m = min
    so far. Every exponent is <= 0, so no mu overflows (docs/spec.md section 7). Start from (inf, 0).
    """
    if v < m:
        if acc > 0.0:
            acc = acc * math.exp(-mu * (m - v))
        return v, acc + 1.0
    return m, acc + math.exp(-mu * (v - m))


@njit(cache=True)
def softmin_value(m: float, acc: float, mu: float) -> float:
    """-(1/mu) log sum exp(-mu v_k), from the streaming state; within log(K)/mu below min."""
    return m - math.log(acc) / mu


@njit(cache=True)
def softplus(x: float, mu: float) -> float:
    """(1/mu) log(1 + exp(mu x)), the smooth max(0, x) of eq. (24), without overflow (D12)."""
    return max(x, 0.0) + math.log1p(math.exp(-mu * abs(x))) / mu


@njit(cache=True)
def clip_norm(x: float, y: float, limit: float) -> tuple[float, float, bool]:
    """D1: (x, y) scaled down to norm limit; True when it was."""
    n = math.sqrt(x * x + y * y)
    if n > limit:
        s = limit / n
        return x * s, y * s, True
    return x, y, False


# ---------------------------------------------------------------------------------------------
# The D8 guard: non-finite input brakes
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def input_flags(
    rx: float,
    ry: float,
    ux: float,
    uy: float,
    ex: float,
    ey: float,
    gx: float,
    gy: float,
    pos: F64,
    vel: F64,
    mask: B1,
    i: int,
) -> int:
    """D8: FLAG_NONFINITE_SELF if the own estimate, error or goal is not finite, else
    FLAG_NONFINITE_NEIGHBOUR if a valid neighbour slot is not finite (it is not dropped: it
    might be close), else 0."""
    self_ok = (
        math.isfinite(rx)
        and math.isfinite(ry)
        and math.isfinite(ux)
        and math.isfinite(uy)
        and math.isfinite(ex)
        and math.isfinite(ey)
        and math.isfinite(gx)
        and math.isfinite(gy)
    )
    if not self_ok:
        return FLAG_NONFINITE_SELF
    for k in range(pos.shape[1]):
        if not mask[i, k]:
            continue
        px, py = pos[i, k, 0], pos[i, k, 1]
        vx, vy = vel[i, k, 0], vel[i, k, 1]
        if not (
            math.isfinite(px) and math.isfinite(py) and math.isfinite(vx) and math.isfinite(vy)
        ):
            return FLAG_NONFINITE_NEIGHBOUR
    return 0


@njit(cache=True, inline="always")
def brake(
    c: KernelConstants, flags: int, ux: float, uy: float
) -> tuple[float, float, float, float]:
    """D8: (u_hat_id, a) = (-w_av, eq. (27) without feed-forward tracking it), i.e. zero ground
    velocity; a = 0 when the own state is not finite (nothing to track from)."""
    bx, by = -c.w_av_x, -c.w_av_y
    ax = 0.0
    ay = 0.0
    if not (flags & FLAG_NONFINITE_SELF):
        dx, dy = ux - bx, uy - by
        g = c.lambda_ * ft_gain(math.sqrt(dx * dx + dy * dy), c.beta_2)
        ax, ay, _ = clip_norm(-g * dx, -g * dy, c.accel_max)
    return bx, by, ax, ay


# ---------------------------------------------------------------------------------------------
# Step 1: direction, eqs. (3)-(7)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def goal_field(
    c: KernelConstants, dgx: float, dgy: float, dist_g: float
) -> tuple[float, float, int]:
    """F_g of eq. (3) from r - r_g = (dgx, dgy): -(r - r_g)/|r - r_g|; 0 at the goal (D6)."""
    if dist_g > c.goal_eps:
        return -dgx / dist_g, -dgy / dist_g, 0
    return 0.0, 0.0, FLAG_AT_GOAL


@njit(cache=True, inline="always")
def blended_field(
    c: KernelConstants,
    rx: float,
    ry: float,
    dgx: float,
    dgy: float,
    dist_g: float,
    fgx: float,
    fgy: float,
    pos: F64,
    mask: B1,
    i: int,
) -> tuple[float, float, float, int, int]:
    """F of eq. (6): sum_j sigma_ij F_ij + prod_j (1 - sigma_ij) F_g, with F_ij of eq. (4) and
    sigma of eq. (5), over the valid neighbours with d_hat <= R_c (D10: at R_c counts).

    Returns (F_x, F_y, nearest d_hat over every valid slot, count in range, flags). D7: a
    coincident neighbour (d_hat <= coincident_eps) gives no direction away from it; its F_ij is
    the right perpendicular of the goal direction (north also at the goal), the same for all.
    """
    fx, fy = 0.0, 0.0
    prod = 1.0
    nearest = math.inf
    count = 0
    flags = 0
    for k in range(pos.shape[1]):
        if not mask[i, k]:
            continue
        jx, jy = rx - pos[i, k, 0], ry - pos[i, k, 1]
        d = math.sqrt(jx * jx + jy * jy)
        if d < nearest:
            nearest = d
        if d > c.R_c:
            continue
        count += 1
        sig = bump(d, c)
        if d > c.coincident_eps:
            fx += sig * jx / d
            fy += sig * jy / d
        else:
            flags |= FLAG_COINCIDENT
            if dist_g > c.goal_eps:
                fx += sig * (-dgy / dist_g)
                fy += sig * (dgx / dist_g)
            else:
                fx += sig
        prod *= 1.0 - sig
    fx += prod * fgx
    fy += prod * fgy
    return fx, fy, nearest, count, flags


@njit(cache=True, inline="always")
def heading(
    c: KernelConstants, fx: float, fy: float, dgx: float, dgy: float, dist_g: float
) -> tuple[float, float, int]:
    """n_i = (cos gamma, sin gamma) of eq. (7), as F/|F| (gamma = atan2(F_y, F_x): no quadrant lost).

    D5, the deadlock rule of eq. (7): |F| <= field_eps counts as zero; then n is the
    perpendicular (-(y - y_g), x - x_g)/|r - r_g|, which in NED seen from above points to the
    right of r - r_g. D6: at the goal with F = 0 there is no direction, n = 0.
    """
    fn = math.sqrt(fx * fx + fy * fy)
    if fn > c.field_eps:
        return fx / fn, fy / fn, 0
    if dist_g > c.goal_eps:
        return -dgy / dist_g, dgx / dist_g, FLAG_DEADLOCK_RULE
    return 0.0, 0.0, FLAG_DEADLOCK_RULE


@njit(cache=True, inline="always")
def direction_step(
    c: KernelConstants, rx: float, ry: float, gx: float, gy: float, pos: F64, mask: B1, i: int
) -> tuple[float, float, float, float, int, int]:
    """Step 1 (eqs. 3-7) at the estimate r_hat = (rx, ry) with goal (gx, gy).

    Returns (n_x, n_y, |r - r_g|, nearest d_hat, count in range, flags).
    """
    dgx, dgy = rx - gx, ry - gy
    dist_g = math.sqrt(dgx * dgx + dgy * dgy)
    fgx, fgy, flags = goal_field(c, dgx, dgy, dist_g)
    fx, fy, nearest, count, f_blend = blended_field(
        c, rx, ry, dgx, dgy, dist_g, fgx, fgy, pos, mask, i
    )
    nx, ny, f_head = heading(c, fx, fy, dgx, dgy, dist_g)
    return nx, ny, dist_g, nearest, count, flags | f_blend | f_head


# ---------------------------------------------------------------------------------------------
# Step 2: speed, eqs. (14a), (39)-(41) and (23)-(26)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def closing_terms(
    c: KernelConstants, jx: float, jy: float, nx: float, ny: float, vx: float, vy: float
) -> tuple[float, float, float, int]:
    """The common terms of docs/spec.md section 7 for one neighbour, r_ji = r_hat_i - r_js = (jx, jy),
    moving at u_js = (vx, vy): den = r_ji . n_i (< 0: i heads toward j) and J = r_ji . u_js
    (> 0: j closes on i). Returns (den floored, den as computed, J, flags).

    D4: a sign-preserving floor on |den| (0 counts as +), so the quotients of eqs. (41) and (26)
    stay finite; the speed saturation (D1) then bounds them.
    """
    den = jx * nx + jy * ny
    J = jx * vx + jy * vy
    raw_den = den
    flags = 0
    if abs(den) < c.den_floor:
        flags = FLAG_DEN_FLOORED
        den = c.den_floor if den >= 0.0 else -c.den_floor
    return den, raw_den, J, flags


@njit(cache=True, inline="always")
def blend_to_nominal(c: KernelConstants, u_ic: float, v: float, d: float) -> float:
    """v1_ij of eq. (40) (and eq. 25): u_ic at d = R_c, v at d = d_s, linear in d between. At
    d = R_c it equals u_ic, so a neighbour entering range is continuous (D10)."""
    span = c.R_c - c.d_s
    return u_ic * (d - c.d_s) / span + v * (c.R_c - d) / span


@njit(cache=True, inline="always")
def speed_eq41(c: KernelConstants, J: float, den: float) -> float:
    """v_j of eq. (41): (1 + eps_i) J / den when j closes in (J > 0), else eps_i J / den."""
    if J > 0.0:
        return (1.0 + c.eps_i) * J / den
    return c.eps_i * J / den


@njit(cache=True, inline="always")
def speed_eq26(c: KernelConstants, J: float, den: float, vx: float, vy: float) -> float:
    """v_j of eq. (26), [eps_i J + (1 - eps_i) u_e d_s] / den, with u_e of eq. (31):
    u_e_const + eps_s |u_js| / d_s."""
    vn = math.sqrt(vx**2 + vy**2)
    u_e = c.u_e_const + c.eps_s * vn / c.d_s
    return (c.eps_i * J + (1.0 - c.eps_i) * u_e * c.d_s) / den


@njit(cache=True, inline="always")
def speed_eq39(
    c: KernelConstants,
    rx: float,
    ry: float,
    nx: float,
    ny: float,
    u_ic: float,
    pos: F64,
    vel: F64,
    mask: B1,
    i: int,
) -> tuple[float, int]:
    """s_i of eq. (39), the robust law (obstacles cannot be told from agents; the default).

    Over the valid neighbours with d_hat <= R_c: if any lies within d_s, the soft-min of v_j
    (eq. 41) over those; else the soft-min of v1_ij (eq. 40) over all in range; else u_ic. May be
    negative: the agent backs away along -n_i (Remark 6). Each v_j is clipped to speed_max (D1)
    before the soft-min, so no inf reaches it.
    """
    flags = 0
    in_ds_m, in_ds_acc = math.inf, 0.0  # soft-min state over neighbours with d_hat <= d_s
    all_m, all_acc = math.inf, 0.0  # soft-min state over every neighbour in range
    for k in range(pos.shape[1]):
        if not mask[i, k]:
            continue
        jx, jy = rx - pos[i, k, 0], ry - pos[i, k, 1]
        d = math.sqrt(jx * jx + jy * jy)
        if d > c.R_c:
            continue
        den, raw_den, J, f = closing_terms(c, jx, jy, nx, ny, vel[i, k, 0], vel[i, k, 1])
        flags |= f
        # D19 (guidance/safety.py): beyond d_s (ramped in up to d_r) a sensed closing speed
        # within the sensing bound may be the velocity bias of a resting neighbour.
        J = closing_deadband(J, d, raw_den, c.d_s, c.d_r, c.closing_deadband_mps)
        v = speed_eq41(c, J, den)
        if abs(v) > c.speed_max:  # D1, before the soft-min so no inf reaches it
            flags |= FLAG_SPEED_SATURATED
            v = c.speed_max if v > 0.0 else -c.speed_max
        if d <= c.d_s:
            in_ds_m, in_ds_acc = softmin_push(in_ds_m, in_ds_acc, v, c.mu)
        all_m, all_acc = softmin_push(all_m, all_acc, blend_to_nominal(c, u_ic, v, d), c.mu)
    if in_ds_acc > 0.0:
        return softmin_value(in_ds_m, in_ds_acc, c.mu), flags
    if all_acc > 0.0:
        return softmin_value(all_m, all_acc, c.mu), flags
    return u_ic, flags


@njit(cache=True, inline="always")
def speed_eq24(
    c: KernelConstants,
    rx: float,
    ry: float,
    nx: float,
    ny: float,
    u_ic: float,
    pos: F64,
    vel: F64,
    mask: B1,
    i: int,
) -> tuple[float, int]:
    """s_i of eq. (24), the cooperative law (option ``speed_law: eq24``; s_i >= 0).

    D12, the reading of (24)'s cases (docs/spec.md section 7): if I_i (eq. 23: den < 0 and
    d_s <= d_hat <= R_c) is not empty, softplus of the soft-min of v1_ij (eq. 25) over I_i; else
    if a neighbour lies within d_s, softplus of the soft-min of v_j (eq. 26) over those; else
    u_ic. Each v_j is clipped to speed_max (D1) before the soft-min.
    """
    flags = 0
    in_ds_m, in_ds_acc = math.inf, 0.0  # soft-min state over neighbours with d_hat <= d_s
    ii_m, ii_acc = math.inf, 0.0  # soft-min state over I_i
    for k in range(pos.shape[1]):
        if not mask[i, k]:
            continue
        jx, jy = rx - pos[i, k, 0], ry - pos[i, k, 1]
        d = math.sqrt(jx * jx + jy * jy)
        if d > c.R_c:
            continue
        den, raw_den, J, f = closing_terms(c, jx, jy, nx, ny, vel[i, k, 0], vel[i, k, 1])
        flags |= f
        v = speed_eq26(c, J, den, vel[i, k, 0], vel[i, k, 1])
        if abs(v) > c.speed_max:  # D1, before the soft-min so no inf reaches it
            flags |= FLAG_SPEED_SATURATED
            v = c.speed_max if v > 0.0 else -c.speed_max
        if d <= c.d_s:
            in_ds_m, in_ds_acc = softmin_push(in_ds_m, in_ds_acc, v, c.mu)
        if raw_den < 0.0 and d >= c.d_s:  # eq. (23): j in I_i
            ii_m, ii_acc = softmin_push(ii_m, ii_acc, blend_to_nominal(c, u_ic, v, d), c.mu)
    if ii_acc > 0.0:
        return softplus(softmin_value(ii_m, ii_acc, c.mu), c.mu), flags
    if in_ds_acc > 0.0:
        return softplus(softmin_value(in_ds_m, in_ds_acc, c.mu), c.mu), flags
    return u_ic, flags


@njit(cache=True, inline="always")
def speed_step(
    c: KernelConstants,
    rx: float,
    ry: float,
    nx: float,
    ny: float,
    dist_g: float,
    pos: F64,
    vel: F64,
    mask: B1,
    i: int,
) -> tuple[float, int]:
    """Step 2: s_i from the nominal speed u_ic (eq. 14a) and the speed law (eq. 39 by default,
    eq. 24 with ``cooperative``); 0 when there is no direction (D6); clipped to speed_max (D1).
    Returns (s_i, flags). The place for a further filter on s_i is the end of this function."""
    u_ic = nominal_speed(dist_g, c)
    if c.cooperative:
        s, flags = speed_eq24(c, rx, ry, nx, ny, u_ic, pos, vel, mask, i)
    else:
        s, flags = speed_eq39(c, rx, ry, nx, ny, u_ic, pos, vel, mask, i)
    if nx == 0.0 and ny == 0.0:
        s = 0.0
    if abs(s) > c.speed_max:  # D1
        flags |= FLAG_SPEED_SATURATED
        s = c.speed_max if s > 0.0 else -c.speed_max
    return s, flags


# ---------------------------------------------------------------------------------------------
# Step 3: acceleration, eqs. (22) and (27)
# ---------------------------------------------------------------------------------------------


@njit(cache=True, inline="always")
def error_gains(c: KernelConstants, ex: float, ey: float) -> tuple[float, float]:
    """The finite-time gains of the output error e = (ex, ey) in eqs. (22), (27) (and in the
    observer, eq. 18): (k_3 |e|^(alpha_1 - 1), k_4 |e|^(alpha_2 - 1)), computed once per
    agent (eq. 22, the safety filter's c_0 and eq. 27 share them)."""
    en = math.sqrt(ex * ex + ey * ey)
    return c.k_3 * ft_gain(en, c.alpha_1), c.k_4 * ft_gain(en, c.alpha_2)


@njit(cache=True, inline="always")
def desired_velocity(
    c: KernelConstants, s: float, nx: float, ny: float, ex: float, ey: float, g1: float
) -> tuple[float, float, int]:
    """u_hat_id of eq. (22) with the s_i the printed (22a) drops (D11, docs/spec.md section 6):
    s_i n_i - k_3 e |e|^(alpha_1 - 1) - w_av, norm clipped to velocity_max (D1); g1 = k_3
    |e|^(alpha_1 - 1) (``error_gains``)."""
    uidx = s * nx - g1 * ex - c.w_av_x
    uidy = s * ny - g1 * ey - c.w_av_y
    uidx, uidy, sat = clip_norm(uidx, uidy, c.velocity_max)
    return uidx, uidy, FLAG_VELOCITY_SATURATED if sat else 0


@njit(cache=True, inline="always")
def desired_velocity_rate(
    c: KernelConstants,
    uidx: float,
    uidy: float,
    prev_x: float,
    prev_y: float,
    rate_prev_x: float,
    rate_prev_y: float,
    has_prev: bool,
    dt: float,
) -> tuple[float, float]:
    """D2: d/dt(u_hat_id) for eq. (27): the backward difference from the previous tick's
    u_hat_id, low-passed (time constant udot_tau, from the previous rate) and norm bounded by
    udot_max. Zero on the first tick (no history) and when dt <= 0."""
    if not (has_prev and dt > 0.0):
        return 0.0, 0.0
    rawx = (uidx - prev_x) / dt
    rawy = (uidy - prev_y) / dt
    blend = dt / (c.udot_tau + dt)
    dux = rate_prev_x + blend * (rawx - rate_prev_x)
    duy = rate_prev_y + blend * (rawy - rate_prev_y)
    dux, duy, _ = clip_norm(dux, duy, c.udot_max)
    return dux, duy


@njit(cache=True, inline="always")
def acceleration(
    c: KernelConstants,
    ux: float,
    uy: float,
    uidx: float,
    uidy: float,
    dux: float,
    duy: float,
    ex: float,
    ey: float,
    safety_mode: int,
    g2: float,
) -> tuple[float, float, int]:
    """a_i of eq. (27): d/dt(u_hat_id) - lambda u_ide |u_ide|^(beta_2 - 1)
    - k_4 e |e|^(alpha_2 - 1), u_ide = u_hat - u_hat_id; norm clipped to accel_max (D1).
    When the safety filter acted (D18): braking priority, maximal-effort tracking of u_hat_id
    (``guidance.safety.track_accel``) instead."""
    qx, qy = ux - uidx, uy - uidy
    gl = c.lambda_ * ft_gain(math.sqrt(qx * qx + qy * qy), c.beta_2)
    ax = dux - gl * qx - g2 * ex
    ay = duy - gl * qy - g2 * ey
    if safety_mode != MODE_NONE:
        ax, ay = track_accel(ux, uy, uidx, uidy, g2 * ex, g2 * ey, c.safety_track_s, c.accel_max)
    ax, ay, sat = clip_norm(ax, ay, c.accel_max)
    return ax, ay, FLAG_ACCEL_SATURATED if sat else 0


@njit(cache=True, inline="always")
def safety_step(
    c: KernelConstants,
    rx: float,
    ry: float,
    uidx: float,
    uidy: float,
    ux: float,
    uy: float,
    ex: float,
    ey: float,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: B1,
    i: int,
    dt: float,
    scratch_px: F64,
    scratch_py: F64,
    scratch_b: F64,
    g1: float,
) -> tuple[float, float, int, int]:
    """D18, the last-resort safety filter (``guidance.safety.safety_filter``), after eq. (22).

    It works on the rate of the estimate v = u + c0, c0 = k_3 e|e|^(alpha_1-1) + w_av, and
    returns the paper's u_hat_id unchanged (mode NONE) whenever that and the current velocity
    keep every barrier. Returns (u_id_x, u_id_y, mode, flags)."""
    c0x, c0y = g1 * ex + c.w_av_x, g1 * ey + c.w_av_y
    fvx, fvy, mode = safety_filter(
        rx, ry, uidx + c0x, uidy + c0y, ux + c0x, uy + c0y, c0x, c0y,
        nbr_pos, nbr_vel, nbr_mask, i,
        c.D_f, c.brake_fraction * c.accel_max, c.accel_max, c.eps_s, c.velocity_max, c.R_c, dt,
        scratch_px, scratch_py, scratch_b,
    )  # fmt: skip
    flags = 0
    if mode == MODE_BRAKE:
        flags = FLAG_SAFETY_BRAKE
    elif mode == MODE_PROJECT:
        flags = FLAG_SAFETY_PROJECT
    elif mode == MODE_INFEASIBLE:
        flags = FLAG_SAFETY_INFEASIBLE
    if mode == MODE_PROJECT or mode == MODE_INFEASIBLE:
        uidx, uidy, _ = clip_norm(fvx - c0x, fvy - c0y, c.velocity_max)
    return uidx, uidy, mode, flags


@njit(cache=True, inline="always")
def acceleration_step(
    c: KernelConstants,
    s: float,
    nx: float,
    ny: float,
    ux: float,
    uy: float,
    ex: float,
    ey: float,
    prev_x: float,
    prev_y: float,
    rate_prev_x: float,
    rate_prev_y: float,
    has_prev: bool,
    dt: float,
    rx: float,
    ry: float,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: B1,
    i: int,
    scratch_px: F64,
    scratch_py: F64,
    scratch_b: F64,
    g1: float,
    g2: float,
) -> tuple[float, float, float, float, float, float, int]:
    """Step 3: u_hat_id (eq. 22), the safety filter (D18), its rate (D2) and a_i (eq. 27) from
    s_i n_i, the estimate u_hat = (ux, uy), the output error e = (ex, ey) and the previous
    tick's u_hat_id and rate; the neighbours (row i) and r_hat = (rx, ry) for the filter.
    Returns (u_id_x, u_id_y, rate_x, rate_y, a_x, a_y, flags): the setpoint is final here."""
    uidx, uidy, flags = desired_velocity(c, s, nx, ny, ex, ey, g1)
    mode = MODE_NONE
    if c.safety_filter and dt > 0.0:
        uidx, uidy, mode, f_safe = safety_step(
            c,
            rx,
            ry,
            uidx,
            uidy,
            ux,
            uy,
            ex,
            ey,
            nbr_pos,
            nbr_vel,
            nbr_mask,
            i,
            dt,
            scratch_px,
            scratch_py,
            scratch_b,
            g1,
        )
        flags |= f_safe
    dux, duy = desired_velocity_rate(
        c, uidx, uidy, prev_x, prev_y, rate_prev_x, rate_prev_y, has_prev, dt
    )
    ax, ay, f_acc = acceleration(c, ux, uy, uidx, uidy, dux, duy, ex, ey, mode, g2)
    return uidx, uidy, dux, duy, ax, ay, flags | f_acc


# ---------------------------------------------------------------------------------------------
# The fleet loop
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def _law_kernel(
    carr: ConstantsArray,
    r_hat: F64,
    u_hat: F64,
    e: F64,
    goal: F64,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: B1,
    dt: float,
    u_id_prev: F64,
    u_id_dot_prev: F64,
    has_prev: B1,
    o_speed: F64,
    o_dir: F64,
    o_u_id: F64,
    o_udot: F64,
    o_a: F64,
    o_flags: NDArray[np.int64],
    o_nearest: F64,
    o_count: NDArray[np.int64],
    o_has_prev: B1,
) -> None:
    """For each agent i: the D8 guard, then the three steps.

    In: the constants, r_hat, u_hat, e, goal ``(N, 2)``, the neighbours ``(N, K, 2)``,
    ``(N, K, 2)``, ``(N, K)``, dt [s] and the ``ControlMemory`` arrays; out: the ``LawOutput``
    arrays in field order and the next ``ControlMemory.has_prev``, written here. Flat
    arguments because packed in tuples they cost ~0.4 us more per call to unbox (3 % of a
    vehicle step). The rows are ``_law_rows``; this checks the shapes and allocates the safety
    filter's work arrays (D18), once per call."""
    if not (
        u_id_prev.shape == r_hat.shape
        and u_id_dot_prev.shape == r_hat.shape
        and has_prev.shape[0] == r_hat.shape[0]
    ):
        raise ValueError("law: memory (ControlMemory) must hold (N, 2), (N, 2), (N,) arrays")
    kk = max(nbr_pos.shape[1], 1)
    px, py, b = np.empty(kk), np.empty(kk), np.empty(kk)
    _law_rows(
        carr, r_hat, u_hat, e, goal, nbr_pos, nbr_vel, nbr_mask, dt, u_id_prev, u_id_dot_prev,
        has_prev, o_speed, o_dir, o_u_id, o_udot, o_a, o_flags, o_nearest, o_count, o_has_prev,
        px, py, b, 0, r_hat.shape[0], px[:0], px[:0],  # no gains asked for: empty views
    )  # fmt: skip


@njit_no_refcount
def _law_rows(
    carr: ConstantsArray,
    r_hat: F64,
    u_hat: F64,
    e: F64,
    goal: F64,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: B1,
    dt: float,
    u_id_prev: F64,
    u_id_dot_prev: F64,
    has_prev: B1,
    o_speed: F64,
    o_dir: F64,
    o_u_id: F64,
    o_udot: F64,
    o_a: F64,
    o_flags: NDArray[np.int64],
    o_nearest: F64,
    o_count: NDArray[np.int64],
    o_has_prev: B1,
    scratch_px: F64,
    scratch_py: F64,
    scratch_b: F64,
    i0: int,
    i1: int,
    o_gain_1: F64,
    o_gain_2: F64,
) -> None:
    """``_law_kernel``'s loop over the agents i0 .. i1-1, compiled without numba's reference
    counting (``_nrt=False``: it allocates nothing): every array handed to a helper, inlined or
    called (the safety filter), otherwise costs an atomic increment and decrement per agent,
    which was ~40 % of the law step (measured with perf: NRT_incref / NRT_decref).

    ``o_gain_1``, ``o_gain_2`` (N,) or empty (not written): the gains of the output error
    k_3 |e|^(alpha_1 - 1) and k_4 |e|^(alpha_2 - 1) used here (``error_gains``; NaN where
    the agent braked), which the observer's next step on the same e needs
    (``guidance.observer._observer_rows``): the batch tick hands them over, two powers less."""
    store_gains = o_gain_1.shape[0] > 0
    c = load_constants(carr[0])
    for i in range(i0, i1):
        rx, ry = r_hat[i, 0], r_hat[i, 1]
        ux, uy = u_hat[i, 0], u_hat[i, 1]
        ex, ey = e[i, 0], e[i, 1]
        gx, gy = goal[i, 0], goal[i, 1]
        pos, vel, mask = nbr_pos, nbr_vel, nbr_mask  # row i of each: no views

        flags = input_flags(rx, ry, ux, uy, ex, ey, gx, gy, pos, vel, mask, i)
        if flags & FLAG_BRAKE:
            uidx, uidy, ax, ay = brake(c, flags, ux, uy)
            s, nx, ny, dux, duy, count = 0.0, 0.0, 0.0, 0.0, 0.0, 0
            nearest = math.nan if flags & FLAG_NONFINITE_SELF else math.inf
            if store_gains:
                o_gain_1[i] = o_gain_2[i] = math.nan
        else:
            g1, g2 = error_gains(c, ex, ey)
            nx, ny, dist_g, nearest, count, f_dir = direction_step(c, rx, ry, gx, gy, pos, mask, i)
            s, f_speed = speed_step(c, rx, ry, nx, ny, dist_g, pos, vel, mask, i)
            uidx, uidy, dux, duy, ax, ay, f_acc = acceleration_step(
                c,
                s,
                nx,
                ny,
                ux,
                uy,
                ex,
                ey,
                u_id_prev[i, 0],
                u_id_prev[i, 1],
                u_id_dot_prev[i, 0],
                u_id_dot_prev[i, 1],
                has_prev[i],
                dt,
                rx,
                ry,
                nbr_pos,
                nbr_vel,
                nbr_mask,
                i,
                scratch_px,
                scratch_py,
                scratch_b,
                g1,
                g2,
            )
            flags = f_dir | f_speed | f_acc
            if store_gains:
                o_gain_1[i], o_gain_2[i] = g1, g2

        o_speed[i] = s
        o_dir[i, 0] = nx
        o_dir[i, 1] = ny
        o_u_id[i, 0] = uidx
        o_u_id[i, 1] = uidy
        o_udot[i, 0] = dux
        o_udot[i, 1] = duy
        o_a[i, 0] = ax
        o_a[i, 1] = ay
        o_flags[i] = flags
        o_nearest[i] = nearest
        o_count[i] = count
        o_has_prev[i] = not (flags & FLAG_BRAKE)  # D2: a brake restarts the derivative filter


# ---------------------------------------------------------------------------------------------
# Python-facing API
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Neighbours:
    """Sensed neighbour states of N agents, K slots each (fleet frame).

    pos_m ``(N, K, 2)`` [m], vel_mps ``(N, K, 2)`` [m/s], mask ``(N, K)`` (True: slot valid).
    Invalid slots may hold anything. Neighbours beyond R_c are ignored by the law.
    """

    pos_m: F64
    vel_mps: F64
    mask: NDArray[np.bool_]

    @staticmethod
    def empty(n: int) -> Neighbours:
        return Neighbours(np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), np.zeros((n, 0), bool))


@dataclass(frozen=True)
class ControlMemory:
    """The controller's state between ticks: previous u_hat_id and its filtered derivative (D2)."""

    u_id_prev: F64  # (N, 2) [m/s]
    u_id_dot: F64  # (N, 2) [m/s^2]
    has_prev: NDArray[np.bool_]  # (N,)

    @staticmethod
    def initial(n: int) -> ControlMemory:
        return ControlMemory(np.zeros((n, 2)), np.zeros((n, 2)), np.zeros(n, bool))


@dataclass(frozen=True)
class LawOutput:
    """Result of one law evaluation for N agents.

    speed_mps ``(N,)`` s_i (eq. 39 / 24, may be < 0); direction ``(N, 2)`` n_i (unit, or 0);
    u_id_mps ``(N, 2)`` u_hat_id (eq. 22); u_id_dot_mps2 ``(N, 2)`` its derivative (D2);
    accel_mps2 ``(N, 2)`` a_i (eq. 27); flags ``(N,)`` FLAG_* bits; nearest_m ``(N,)`` smallest
    sensed d_hat (inf if none); in_range ``(N,)`` neighbours with d_hat <= R_c.
    """

    speed_mps: F64
    direction: F64
    u_id_mps: F64
    u_id_dot_mps2: F64
    accel_mps2: F64
    flags: NDArray[np.int64]
    nearest_m: F64
    in_range: NDArray[np.int64]


def _f64(x: Any) -> F64:
    """x as a C-contiguous float64 array, without a copy when it already is one."""
    if isinstance(x, np.ndarray) and x.dtype == np.float64 and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(x, dtype=np.float64)


def _bool(x: Any) -> B1:
    """x as a C-contiguous bool array, without a copy when it already is one."""
    if isinstance(x, np.ndarray) and x.dtype == np.bool_ and x.flags.c_contiguous:
        return x
    return np.ascontiguousarray(x, dtype=np.bool_)


class Law:
    """The bound law. ``law(r_hat, u_hat, e, goal, neighbours, dt_s, memory)``.

    r_hat_m, u_hat_mps, e_m (= y - r_hat, the output error), goal_m: ``(N, 2)``.
    Returns ``(LawOutput, ControlMemory)``; the inputs are not modified. ``constants`` holds the
    kernels' constants (``guidance.constants``); ``c`` is their record, by name (``law.c.d_s``).
    """

    def __init__(self, params: LawParams) -> None:
        self.params = params
        self.derived = derive(params)
        self.constants: Constants = make_constants(params, self.derived)
        self.c_array: ConstantsArray = self.constants.array  # what the kernels take
        self.c: KernelConstants = self.constants.record  # by name from Python: law.c.d_s

    def __call__(
        self,
        r_hat_m: F64,
        u_hat_mps: F64,
        e_m: F64,
        goal_m: F64,
        neighbours: Neighbours,
        dt_s: float,
        memory: ControlMemory,
    ) -> tuple[LawOutput, ControlMemory]:
        r = _f64(r_hat_m)
        n = r.shape[0]
        u, e, g = _f64(u_hat_mps), _f64(e_m), _f64(goal_m)
        for name, arr in (("r_hat_m", r), ("u_hat_mps", u), ("e_m", e), ("goal_m", g)):
            if arr.shape != (n, 2):
                raise ValueError(f"{name} must have shape ({n}, 2), got {arr.shape}")
        pos, vel = _f64(neighbours.pos_m), _f64(neighbours.vel_mps)
        mask = _bool(neighbours.mask)
        if pos.ndim != 3 or pos.shape[0] != n or pos.shape[2] != 2:
            raise ValueError(f"neighbours.pos_m must have shape ({n}, K, 2), got {pos.shape}")
        if vel.shape != pos.shape or mask.shape != pos.shape[:2]:
            raise ValueError("neighbours.vel_mps / mask shapes do not match pos_m")
        u_prev, u_dot = _f64(memory.u_id_prev), _f64(memory.u_id_dot)
        has_prev = _bool(memory.has_prev)
        speed = np.empty(n)
        direction = np.empty((n, 2))
        u_id = np.empty((n, 2))
        udot = np.empty((n, 2))
        acc = np.empty((n, 2))
        flags = np.empty(n, np.int64)
        nearest = np.empty(n)
        count = np.empty(n, np.int64)
        ok = np.empty(n, np.bool_)
        dt = float(dt_s) if math.isfinite(dt_s) else 0.0
        _law_kernel(
            self.c_array,
            r,
            u,
            e,
            g,
            pos,
            vel,
            mask,
            dt,
            u_prev,
            u_dot,
            has_prev,
            speed,
            direction,
            u_id,
            udot,
            acc,
            flags,
            nearest,
            count,
            ok,
        )
        new_memory = ControlMemory(u_id, udot, ok)  # shared read-only with the output
        return LawOutput(speed, direction, u_id, udot, acc, flags, nearest, count), new_memory


def make_law(params: LawParams) -> Law:
    """Bind the parameters once (derived quantities computed here) and return the law."""
    return Law(params)


def warm_up(law: Law) -> None:
    """Compile the law's and the observer's kernels (a few seconds on the first run, cached on
    disk afterwards)."""
    z = np.zeros((1, 2))
    nb = Neighbours(np.ones((1, 1, 2)) * 50.0, np.zeros((1, 1, 2)), np.ones((1, 1), bool))
    _, mem = law(z, z, z, z + 100.0, nb, 0.02, ControlMemory.initial(1))
    law(z, z, z, z + 100.0, nb, 0.02, mem)
    observer_step(law, z, z, z, z, 0.02)
