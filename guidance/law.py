"""The paper's robust, distributed law (eqs. 3-7, 14a, 22, 24-27, 39-41), vectorised.

One implementation serves the per-vehicle service (N = 1) and the batch simulator (a fleet):
``make_law(params)`` binds the parameters once and returns a ``Law``; ``Law.__call__`` evaluates
the law for N agents, each with up to K sensed neighbours, in one JIT-compiled loop.

Shapes: agents ``(N, 2)``; neighbours ``(N, K, 2)`` with a validity mask ``(N, K)``. Frame: the
fleet frame, (x, y) = (north, east) in metres. No I/O, clock, logging or threads here.

Every singular point of SPEC section 7 is decided where it is coded; ``docs/decisions.md``
(D1-D9) collects them. Status bits in ``LawOutput.flags`` say which guard acted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .params import Derived, LawParams, derive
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


class LawConstants(NamedTuple):
    """Flat float constants handed to the compiled kernels (built once by ``make_law``)."""

    d_s: float
    R_c: float
    d_r: float
    eps_i: float
    eps_s: float
    k_1: float
    k_2: float
    k_3: float
    k_4: float
    R_1: float
    alpha_r: float
    alpha_1: float
    alpha_2: float
    bump_a: float
    bump_b: float
    bump_c: float
    bump_d: float
    u_e_const: float
    mu: float
    lambda_: float
    beta_2: float
    w_av_x: float
    w_av_y: float
    speed_max: float
    velocity_max: float
    accel_max: float
    udot_tau: float
    udot_max: float
    den_floor: float
    field_eps: float
    goal_eps: float
    coincident_eps: float
    cooperative: float  # 1.0: eq. 23-26 (cooperative agents); 0.0: eq. 39-41 (default)
    safety_on: float  # 1.0: the safety filter of guidance.safety acts (D18)
    safety_D_f: float  # its floor on the estimated distance, d_m + eps_s + delta_e
    brake_accel: float
    safety_track_s: float
    closing_deadband: float  # eq. (41) beyond d_s: closing-speed deadband (D19)


def constants(p: LawParams, d: Derived | None = None) -> LawConstants:
    d = derive(p) if d is None else d
    return LawConstants(
        d_s=p.d_s,
        R_c=p.R_c,
        d_r=p.d_r,
        eps_i=p.eps_i,
        eps_s=p.eps_s,
        k_1=p.k_1,
        k_2=d.k_2,
        k_3=p.k_3,
        k_4=p.k_4,
        R_1=d.R_1,
        alpha_r=p.alpha_r,
        alpha_1=p.alpha_1,
        alpha_2=p.alpha_2,
        bump_a=d.bump_a,
        bump_b=d.bump_b,
        bump_c=d.bump_c,
        bump_d=d.bump_d,
        u_e_const=d.u_e_const,
        mu=p.mu,
        lambda_=p.lambda_,
        beta_2=p.beta_2,
        w_av_x=p.w_av[0],
        w_av_y=p.w_av[1],
        speed_max=p.speed_max,
        velocity_max=p.velocity_max,
        accel_max=p.accel_max,
        udot_tau=p.udot_tau,
        udot_max=p.udot_max,
        den_floor=p.den_floor,
        field_eps=p.field_eps,
        goal_eps=p.goal_eps,
        coincident_eps=p.coincident_eps,
        cooperative=1.0 if p.speed_law == "eq24" else 0.0,
        safety_on=1.0 if p.safety_filter else 0.0,
        safety_D_f=d.D_f,
        brake_accel=p.brake_fraction * p.accel_max,
        safety_track_s=p.safety_track_s,
        closing_deadband=p.closing_deadband_mps,
    )


@njit(cache=True)
def unpack_constants(a: F64) -> LawConstants:
    """Rebuild the constants inside compiled code from their array form (fast to pass)."""
    return LawConstants(
        a[0],
        a[1],
        a[2],
        a[3],
        a[4],
        a[5],
        a[6],
        a[7],
        a[8],
        a[9],
        a[10],
        a[11],
        a[12],
        a[13],
        a[14],
        a[15],
        a[16],
        a[17],
        a[18],
        a[19],
        a[20],
        a[21],
        a[22],
        a[23],
        a[24],
        a[25],
        a[26],
        a[27],
        a[28],
        a[29],
        a[30],
        a[31],
        a[32],
        a[33],
        a[34],
        a[35],
        a[36],
        a[37],
    )


# ---------------------------------------------------------------------------------------------
# Scalar building blocks (compiled; callable from Python too, which the tests do)
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def ft_gain(norm: float, power: float) -> float:
    """|x|^(p-1), the scalar factor of x |x|^(p-1); 0 at x = 0 (SPEC section 5)."""
    if norm <= 0.0:
        return 0.0
    return math.pow(norm, power - 1.0)


@njit(cache=True)
def bump(d: float, c: LawConstants) -> float:
    """sigma(d) of eq. (5): 1 below d_r (and below d_m, D7), cubic on [d_r, R_c], 0 beyond R_c."""
    if d < c.d_r:
        return 1.0
    if d > c.R_c:
        return 0.0
    return ((c.bump_a * d + c.bump_b) * d + c.bump_c) * d + c.bump_d


@njit(cache=True)
def nominal_speed(dist_goal: float, c: LawConstants) -> float:
    """u_ic of eq. (14a): k_1 tanh(|r - r_g|) beyond R_1, k_2 |r - r_g|^alpha_r inside."""
    if dist_goal > c.R_1:
        return c.k_1 * math.tanh(dist_goal)
    if dist_goal <= 0.0:
        return 0.0
    return c.k_2 * math.pow(dist_goal, c.alpha_r)


@njit(cache=True)
def softmin_push(m: float, acc: float, v: float, mu: float) -> tuple[float, float]:
    """Streaming soft-min: state (m, acc) with acc = sum exp(-mu (v_k - m)), m = min so far.

    Every exponent is <= 0, so no mu overflows (SPEC section 7). Start from (inf, 0).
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
    """(1/mu) log(1 + exp(mu x)), the smooth max(0, x) of eq. (24), without overflow."""
    return max(x, 0.0) + math.log1p(math.exp(-mu * abs(x))) / mu


@njit(cache=True)
def _clip_norm(x: float, y: float, limit: float) -> tuple[float, float, bool]:
    n = math.sqrt(x * x + y * y)
    if n > limit:
        s = limit / n
        return x * s, y * s, True
    return x, y, False


# ---------------------------------------------------------------------------------------------
# The per-agent law
# ---------------------------------------------------------------------------------------------


@njit(cache=True)
def _agent(
    c: LawConstants,
    i: int,
    r_hat: F64,
    u_hat: F64,
    e: F64,
    goal: F64,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: NDArray[np.bool_],
    dt: float,
    u_id_prev: F64,
    u_id_dot_prev: F64,
    has_prev: NDArray[np.bool_],
    out_speed: F64,
    out_dir: F64,
    out_u_id: F64,
    out_udot: F64,
    out_a: F64,
    out_flags: NDArray[np.int64],
    out_nearest: F64,
    out_count: NDArray[np.int64],
) -> None:
    flags = 0
    rx, ry = r_hat[i, 0], r_hat[i, 1]
    ux, uy = u_hat[i, 0], u_hat[i, 1]
    ex, ey = e[i, 0], e[i, 1]
    gx, gy = goal[i, 0], goal[i, 1]
    K = nbr_pos.shape[1]

    # D8: non-finite input -> brake (zero ground velocity, u_hat_id = -w_av), flagged.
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
        flags |= FLAG_NONFINITE_SELF
    nearest = math.inf
    count = 0
    if self_ok:
        for k in range(K):
            if not nbr_mask[i, k]:
                continue
            px, py = nbr_pos[i, k, 0], nbr_pos[i, k, 1]
            vx, vy = nbr_vel[i, k, 0], nbr_vel[i, k, 1]
            if not (
                math.isfinite(px) and math.isfinite(py) and math.isfinite(vx) and math.isfinite(vy)
            ):
                flags |= FLAG_NONFINITE_NEIGHBOUR
                break
    if flags & FLAG_BRAKE:
        out_speed[i] = 0.0
        out_dir[i, 0] = 0.0
        out_dir[i, 1] = 0.0
        bx, by = -c.w_av_x, -c.w_av_y
        out_u_id[i, 0] = bx
        out_u_id[i, 1] = by
        ax = 0.0
        ay = 0.0
        if not (flags & FLAG_NONFINITE_SELF):
            # eq. (27) without feed-forward, tracking the brake velocity
            dx, dy = ux - bx, uy - by
            g = c.lambda_ * ft_gain(math.sqrt(dx * dx + dy * dy), c.beta_2)
            ax, ay, _ = _clip_norm(-g * dx, -g * dy, c.accel_max)
        out_a[i, 0] = ax
        out_a[i, 1] = ay
        out_udot[i, 0] = 0.0
        out_udot[i, 1] = 0.0
        out_flags[i] = flags
        out_nearest[i] = math.nan if flags & FLAG_NONFINITE_SELF else nearest
        out_count[i] = 0
        return

    # eq. (3): attractive field, 0 at the goal (D6).
    dgx, dgy = rx - gx, ry - gy
    dist_g = math.sqrt(dgx * dgx + dgy * dgy)
    if dist_g > c.goal_eps:
        fgx, fgy = -dgx / dist_g, -dgy / dist_g
    else:
        fgx, fgy = 0.0, 0.0
        flags |= FLAG_AT_GOAL

    # eqs. (4)-(6): repulsive fields blended by the bump; only neighbours with d_hat <= R_c.
    fx, fy = 0.0, 0.0
    prod = 1.0
    for k in range(K):
        if not nbr_mask[i, k]:
            continue
        jx, jy = rx - nbr_pos[i, k, 0], ry - nbr_pos[i, k, 1]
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
            # D7: coincident: no direction away from j exists; flee to the right of the goal
            # direction (or north when also at the goal). Any fixed choice, same for all.
            flags |= FLAG_COINCIDENT
            if dist_g > c.goal_eps:
                fx += sig * (-dgy / dist_g)
                fy += sig * (dgx / dist_g)
            else:
                fx += sig
        prod *= 1.0 - sig
    fx += prod * fgx
    fy += prod * fgy

    # eq. (7): direction; atan2 keeps the quadrant. |F| <= field_eps counts as zero (D5): the
    # perpendicular (-(y - y_g), x - x_g), which in NED seen from above points to the right of
    # r - r_g. At the goal with F = 0 there is no direction and the speed is 0 (D6).
    fn = math.sqrt(fx * fx + fy * fy)
    if fn > c.field_eps:
        nx, ny = fx / fn, fy / fn
    elif dist_g > c.goal_eps:
        flags |= FLAG_DEADLOCK_RULE
        nx, ny = -dgy / dist_g, dgx / dist_g
    else:
        flags |= FLAG_DEADLOCK_RULE
        nx, ny = 0.0, 0.0

    # eq. (14a)
    u_ic = nominal_speed(dist_g, c)

    # Speed: eq. (39)-(41) by default, eq. (23)-(26) as an option.
    span = c.R_c - c.d_s
    in_ds_m, in_ds_acc = math.inf, 0.0  # soft-min over neighbours with d_hat <= d_s
    all_m, all_acc = math.inf, 0.0  # soft-min over every neighbour in range (eq. 39) / I_i (eq. 24)
    for k in range(K):
        if not nbr_mask[i, k]:
            continue
        jx, jy = rx - nbr_pos[i, k, 0], ry - nbr_pos[i, k, 1]
        d = math.sqrt(jx * jx + jy * jy)
        if d > c.R_c:
            continue
        den = jx * nx + jy * ny  # r_ji . n_i (< 0: i heads toward j)
        J = jx * nbr_vel[i, k, 0] + jy * nbr_vel[i, k, 1]  # r_ji . u_js (> 0: j closes on i)
        raw_den = den
        if abs(den) < c.den_floor:
            # D4: sign-preserving floor (0 counts as +): the quotient stays finite; the speed
            # saturation (D1) then bounds it.
            flags |= FLAG_DEN_FLOORED
            den = c.den_floor if den >= 0.0 else -c.den_floor
        if c.cooperative == 0.0:
            # D19 (guidance/safety.py): beyond d_s (ramped in up to d_r) a sensed closing speed
            # within the sensing bound may be the velocity bias of a resting neighbour.
            J = closing_deadband(J, d, raw_den, c.d_s, c.d_r, c.closing_deadband)
            # eq. (41)
            if J > 0.0:
                v = (1.0 + c.eps_i) * J / den
            else:
                v = c.eps_i * J / den
            if abs(v) > c.speed_max:  # D1, before the soft-min so no inf reaches it
                flags |= FLAG_SPEED_SATURATED
                v = c.speed_max if v > 0.0 else -c.speed_max
            if d <= c.d_s:
                in_ds_m, in_ds_acc = softmin_push(in_ds_m, in_ds_acc, v, c.mu)
            # eq. (40); at d = R_c it equals u_ic, so entering range is continuous.
            v1 = u_ic * (d - c.d_s) / span + v * (c.R_c - d) / span
            all_m, all_acc = softmin_push(all_m, all_acc, v1, c.mu)
        else:
            # eq. (26) with u_e of eq. (31)
            vn = math.sqrt(nbr_vel[i, k, 0] ** 2 + nbr_vel[i, k, 1] ** 2)
            u_e = c.u_e_const + c.eps_s * vn / c.d_s
            v = (c.eps_i * J + (1.0 - c.eps_i) * u_e * c.d_s) / den
            if abs(v) > c.speed_max:  # D1, before the soft-min so no inf reaches it
                flags |= FLAG_SPEED_SATURATED
                v = c.speed_max if v > 0.0 else -c.speed_max
            if d <= c.d_s:
                in_ds_m, in_ds_acc = softmin_push(in_ds_m, in_ds_acc, v, c.mu)
            if raw_den < 0.0 and d >= c.d_s:  # eq. (23): j in I_i
                v1 = u_ic * (d - c.d_s) / span + v * (c.R_c - d) / span  # eq. (25)
                all_m, all_acc = softmin_push(all_m, all_acc, v1, c.mu)

    if c.cooperative == 0.0:
        # eq. (39), may be negative: the agent backs away along -n_i (Remark 6).
        if in_ds_acc > 0.0:
            s = softmin_value(in_ds_m, in_ds_acc, c.mu)
        elif all_acc > 0.0:
            s = softmin_value(all_m, all_acc, c.mu)
        else:
            s = u_ic
    else:
        # eq. (24), read as SPEC section 7: I_i first, then neighbours within d_s, else u_ic.
        if all_acc > 0.0:
            s = softplus(softmin_value(all_m, all_acc, c.mu), c.mu)
        elif in_ds_acc > 0.0:
            s = softplus(softmin_value(in_ds_m, in_ds_acc, c.mu), c.mu)
        else:
            s = u_ic
    if nx == 0.0 and ny == 0.0:
        s = 0.0
    if abs(s) > c.speed_max:  # D1
        flags |= FLAG_SPEED_SATURATED
        s = c.speed_max if s > 0.0 else -c.speed_max

    # eq. (22) with the s_i the printed (22a) drops (SPEC section 6):
    # u_hat_id = s_i n_i - k_3 e |e|^(alpha_1 - 1) - w_av
    en = math.sqrt(ex * ex + ey * ey)
    g1 = c.k_3 * ft_gain(en, c.alpha_1)
    uidx = s * nx - g1 * ex - c.w_av_x
    uidy = s * ny - g1 * ey - c.w_av_y
    uidx, uidy, vsat = _clip_norm(uidx, uidy, c.velocity_max)
    if vsat:
        flags |= FLAG_VELOCITY_SATURATED

    # ---- SAFETY FILTER (issue 10, D18; guidance/safety.py), after eq. (22). It works on the
    # rate of the estimate v = u + c0, c0 = k_3 e|e|^(alpha_1-1) + w_av,
    # and returns the paper's u_hat_id unchanged (mode NONE) whenever that and the current
    # velocity keep every barrier (S1).
    safety_mode = MODE_NONE
    if c.safety_on != 0.0 and dt > 0.0:
        c0x, c0y = g1 * ex + c.w_av_x, g1 * ey + c.w_av_y
        scratch = np.empty((3, max(K, 1)))
        fvx, fvy, safety_mode = safety_filter(
            rx, ry, uidx + c0x, uidy + c0y, ux + c0x, uy + c0y, c0x, c0y,
            nbr_pos, nbr_vel, nbr_mask, i,
            c.safety_D_f, c.brake_accel, c.accel_max, c.eps_s, c.velocity_max, c.R_c, dt,
            scratch[0], scratch[1], scratch[2],
        )  # fmt: skip
        if safety_mode == MODE_BRAKE:
            flags |= FLAG_SAFETY_BRAKE
        elif safety_mode == MODE_PROJECT:
            flags |= FLAG_SAFETY_PROJECT
        elif safety_mode == MODE_INFEASIBLE:
            flags |= FLAG_SAFETY_INFEASIBLE
        if safety_mode == MODE_PROJECT or safety_mode == MODE_INFEASIBLE:
            uidx, uidy, _ = _clip_norm(fvx - c0x, fvy - c0y, c.velocity_max)
    # ---- end SAFETY FILTER (the acceleration override follows eq. 27 below)

    # D2: d/dt(u_hat_id) by a backward difference between ticks, low-passed (udot_tau) and
    # bounded (udot_max). Zero on the first tick (no history) and when dt <= 0.
    if has_prev[i] and dt > 0.0:
        rawx = (uidx - u_id_prev[i, 0]) / dt
        rawy = (uidy - u_id_prev[i, 1]) / dt
        blend = dt / (c.udot_tau + dt)
        dux = u_id_dot_prev[i, 0] + blend * (rawx - u_id_dot_prev[i, 0])
        duy = u_id_dot_prev[i, 1] + blend * (rawy - u_id_dot_prev[i, 1])
        dux, duy, _ = _clip_norm(dux, duy, c.udot_max)
    else:
        dux, duy = 0.0, 0.0

    # eq. (27): a = d/dt(u_hat_id) - lambda u_ide |u_ide|^(beta_2 - 1) - k_4 e |e|^(alpha_2 - 1)
    qx, qy = ux - uidx, uy - uidy
    gl = c.lambda_ * ft_gain(math.sqrt(qx * qx + qy * qy), c.beta_2)
    g2 = c.k_4 * ft_gain(en, c.alpha_2)
    ax = dux - gl * qx - g2 * ex
    ay = duy - gl * qy - g2 * ey
    if safety_mode != MODE_NONE:
        # SAFETY FILTER, acceleration (D18): braking priority, max-effort tracking of u_hat_id
        ax, ay = track_accel(ux, uy, uidx, uidy, g2 * ex, g2 * ey, c.safety_track_s, c.accel_max)
    ax, ay, asat = _clip_norm(ax, ay, c.accel_max)
    if asat:
        flags |= FLAG_ACCEL_SATURATED

    out_speed[i] = s
    out_dir[i, 0] = nx
    out_dir[i, 1] = ny
    out_u_id[i, 0] = uidx
    out_u_id[i, 1] = uidy
    out_udot[i, 0] = dux
    out_udot[i, 1] = duy
    out_a[i, 0] = ax
    out_a[i, 1] = ay
    out_flags[i] = flags
    out_nearest[i] = nearest
    out_count[i] = count


@njit(cache=True)
def _law_kernel(
    carr: F64,
    r_hat: F64,
    u_hat: F64,
    e: F64,
    goal: F64,
    nbr_pos: F64,
    nbr_vel: F64,
    nbr_mask: NDArray[np.bool_],
    dt: float,
    u_id_prev: F64,
    u_id_dot_prev: F64,
    has_prev: NDArray[np.bool_],
    out_speed: F64,
    out_dir: F64,
    out_u_id: F64,
    out_udot: F64,
    out_a: F64,
    out_flags: NDArray[np.int64],
    out_nearest: F64,
    out_count: NDArray[np.int64],
) -> None:
    c = unpack_constants(carr)
    for i in range(r_hat.shape[0]):
        _agent(
            c,
            i,
            r_hat,
            u_hat,
            e,
            goal,
            nbr_pos,
            nbr_vel,
            nbr_mask,
            dt,
            u_id_prev,
            u_id_dot_prev,
            has_prev,
            out_speed,
            out_dir,
            out_u_id,
            out_udot,
            out_a,
            out_flags,
            out_nearest,
            out_count,
        )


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


class Law:
    """The bound law. ``law(r_hat, u_hat, e, goal, neighbours, dt_s, memory)``.

    r_hat_m, u_hat_mps, e_m (= y - r_hat, the output error), goal_m: ``(N, 2)``.
    Returns ``(LawOutput, ControlMemory)``; the inputs are not modified.
    """

    def __init__(self, params: LawParams) -> None:
        self.params = params
        self.derived = derive(params)
        self.c = constants(params, self.derived)
        self.c_array = np.array(self.c, dtype=np.float64)  # what the kernels take (fast to pass)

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
        mask = neighbours.mask
        if mask.dtype != np.bool_ or not mask.flags.c_contiguous:
            mask = np.ascontiguousarray(mask, dtype=np.bool_)
        if pos.ndim != 3 or pos.shape[0] != n or pos.shape[2] != 2:
            raise ValueError(f"neighbours.pos_m must have shape ({n}, K, 2), got {pos.shape}")
        if vel.shape != pos.shape or mask.shape != pos.shape[:2]:
            raise ValueError("neighbours.vel_mps / mask shapes do not match pos_m")
        speed = np.empty(n)
        direction = np.empty((n, 2))
        u_id = np.empty((n, 2))
        udot = np.empty((n, 2))
        acc = np.empty((n, 2))
        flags = np.empty(n, np.int64)
        nearest = np.empty(n)
        count = np.empty(n, np.int64)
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
            _f64(memory.u_id_prev),
            _f64(memory.u_id_dot),
            np.ascontiguousarray(memory.has_prev, dtype=np.bool_),
            speed,
            direction,
            u_id,
            udot,
            acc,
            flags,
            nearest,
            count,
        )
        ok = (flags & FLAG_BRAKE) == 0
        new_memory = ControlMemory(u_id, udot, ok)  # shared read-only with the output
        return LawOutput(speed, direction, u_id, udot, acc, flags, nearest, count), new_memory


def constants_array(c: Law | LawConstants | F64) -> F64:
    """The array form of the constants from a Law, a LawConstants or an array (no copy if array)."""
    if isinstance(c, np.ndarray):
        return c
    if isinstance(c, Law):
        return c.c_array
    return np.array(c, dtype=np.float64)


def make_law(params: LawParams) -> Law:
    """Bind the parameters once (derived quantities computed here) and return the law."""
    return Law(params)


def warm_up(law: Law) -> None:
    """Compile the kernels (a few seconds on the first run, cached on disk afterwards)."""
    from .observer import observer_step

    z = np.zeros((1, 2))
    nb = Neighbours(np.ones((1, 1, 2)) * 50.0, np.zeros((1, 1, 2)), np.ones((1, 1), bool))
    _, mem = law(z, z, z, z + 100.0, nb, 0.02, ControlMemory.initial(1))
    law(z, z, z, z + 100.0, nb, 0.02, mem)
    observer_step(law.c_array, z, z, z, z, 0.02)
