"""Firmware-like horizontal dynamics (``sim.vehicles.<i>.dynamics=firmware``).

The ideal plant (``sim_bridge.plant.Plant``, the paper's eq. 1) integrates the setpoint's
acceleration exactly. A real multirotor does not: its firmware closes a velocity loop
(PI with integrator on the velocity error, plus the acceleration feed-forward), the
acceleration is bounded by the tilt (lean) limit, the attitude loop lags, and the airframe
has drag, which the integrator must hold against (integrator wind-up: at speed the integrator
carries the drag compensation; when the command drops it keeps pushing). Per tick:

    ArduCopter:  (v_t, a_t) shaped from (v_sp, a_ff) with |a_t| <= WPNAV_ACCEL
    PX4:         (v_t, a_t) = (v_sp, a_ff)
    e      = v_t - v_ground
    I     += ki e dt            (not while saturated: anti-windup, |I| <= i_max)
    a_cmd  = a_t + kp e + I     |a_cmd| <= g tan(tilt_max)
    a_th  += (1 - exp(-dt / lag)) (a_cmd - a_th)
    u'     = a_th - c1 u - c2 |u| u     (u: air-relative velocity; drag)
    r'     = u + w

Parameters are the firmware defaults (names given) and the simulator's airframe, fitted to the
real SITL numbers measured (docs/mavsim.md, "Firmware vs fts-sim").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

G_MPS2 = 9.80665


@dataclass(frozen=True)
class LoopParams:
    kp_per_s: float  # velocity P gain (acceleration per velocity error)
    ki_per_s2: float  # velocity I gain
    i_max_mps2: float  # integrator limit
    tilt_max_deg: float  # lean-angle limit -> |a| <= g tan(tilt)
    lag_s: float  # attitude / thrust response (first order)
    drag_lin_per_s: float  # linear drag [1/s] (PX4 SIH: SIH_KDV / SIH_MASS)
    drag_quad_per_m: float  # quadratic drag [1/m] (ArduPilot SITL frame)
    accel_shape_mps2: float  # input shaping of the target (0: none)
    shape_gain_per_s: float  # shaping's velocity gain
    speed_max_mps: float  # velocity setpoint limit (0: none)
    jerk_max_mps3: float = 0.0  # jerk limit of the shaped acceleration (0: none)


# PX4 main, SIH airframe: MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4, MPC_TILTMAX_AIR 45 deg,
# MPC_XY_VEL_MAX 12 m/s; SIH_KDV 1 N/(m/s), SIH_MASS 1 kg -> linear drag 1 /s (the issue's
# "integrator holds ~5 m/s^2 against drag" at ~5 m/s).
PX4_SIH = LoopParams(1.8, 0.4, 9.0, 45.0, 0.2, 1.0, 0.0, 0.0, 0.0, 12.0)
# ArduCopter 4.x: PSC_VELXY_P 2.0, PSC_VELXY_I 1.0, PSC_VELXY_IMAX 1000 cm/s^2, ANGLE_MAX
# 30 deg; GUIDED shapes the velocity target (input_vel_accel_xy) at WPNAV_ACCEL 250 cm/s^2 with
# PSC_JERK_XY 5 m/s^3 (shaping gain 3 /s fitted) and limits it to the guided speed (measured
# plateau 10.24 m/s with 19 m/s commanded; the run: at most 10.6 m/s); quadratic drag
# such that 30 deg of lean balances it at 10.6 m/s: c2 = g tan 30 / 10.6^2.
AP_COPTER = LoopParams(
    kp_per_s=2.0,
    ki_per_s2=1.0,
    i_max_mps2=10.0,
    tilt_max_deg=30.0,
    lag_s=0.15,
    drag_lin_per_s=0.0,
    drag_quad_per_m=G_MPS2 * math.tan(math.radians(30.0)) / 10.6**2,
    accel_shape_mps2=2.5,
    shape_gain_per_s=3.0,
    speed_max_mps=10.24,
    jerk_max_mps3=5.0,
)


def params_for(dialect: str) -> LoopParams:
    return PX4_SIH if dialect == "px4" else AP_COPTER


def _clip(x: float, y: float, limit: float) -> tuple[float, float]:
    n = math.hypot(x, y)
    if n > limit > 0.0:
        return x * limit / n, y * limit / n
    return x, y


class FirmwareLoop:
    """The horizontal state of one vehicle flown by its firmware's velocity loop."""

    def __init__(self, p: LoopParams) -> None:
        self.p = p
        self.u = (0.0, 0.0)  # air-relative velocity
        self.integ = (0.0, 0.0)
        self.a_th = (0.0, 0.0)
        self.v_t = (0.0, 0.0)  # shaped target (ArduCopter)
        self.a_t = (0.0, 0.0)  # shaped acceleration (ArduCopter)
        self.saturated = False

    def reset(self, v_ground: tuple[float, float]) -> None:
        self.integ = (0.0, 0.0)
        self.a_th = (0.0, 0.0)
        self.v_t = v_ground
        self.a_t = (0.0, 0.0)

    def step(
        self,
        v_sp: tuple[float, float],
        a_ff: tuple[float, float],
        wind: tuple[float, float],
        dt: float,
    ) -> tuple[float, float]:
        """Advance by dt; returns the ground velocity after the step (u + w)."""
        p = self.p
        if p.speed_max_mps > 0.0:
            v_sp = _clip(v_sp[0], v_sp[1], p.speed_max_mps)
        vg = (self.u[0] + wind[0], self.u[1] + wind[1])
        if p.accel_shape_mps2 > 0.0:
            at = (
                a_ff[0] + p.shape_gain_per_s * (v_sp[0] - self.v_t[0]),
                a_ff[1] + p.shape_gain_per_s * (v_sp[1] - self.v_t[1]),
            )
            at = _clip(at[0], at[1], p.accel_shape_mps2)
            if p.jerk_max_mps3 > 0.0:
                dj = _clip(at[0] - self.a_t[0], at[1] - self.a_t[1], p.jerk_max_mps3 * dt)
                at = (self.a_t[0] + dj[0], self.a_t[1] + dj[1])
            self.a_t = at
            self.v_t = (self.v_t[0] + at[0] * dt, self.v_t[1] + at[1] * dt)
            vt = self.v_t
        else:
            vt, at = v_sp, a_ff
        e = (vt[0] - vg[0], vt[1] - vg[1])
        if not self.saturated:
            ix = self.integ[0] + p.ki_per_s2 * e[0] * dt
            iy = self.integ[1] + p.ki_per_s2 * e[1] * dt
            self.integ = _clip(ix, iy, p.i_max_mps2)
        ax = at[0] + p.kp_per_s * e[0] + self.integ[0]
        ay = at[1] + p.kp_per_s * e[1] + self.integ[1]
        a_lim = G_MPS2 * math.tan(math.radians(p.tilt_max_deg))
        self.saturated = math.hypot(ax, ay) > a_lim
        ax, ay = _clip(ax, ay, a_lim)
        alpha = 1.0 - math.exp(-dt / p.lag_s)
        self.a_th = (
            self.a_th[0] + alpha * (ax - self.a_th[0]),
            self.a_th[1] + alpha * (ay - self.a_th[1]),
        )
        ux, uy = self.u
        s = math.hypot(ux, uy)
        dx = -p.drag_lin_per_s * ux - p.drag_quad_per_m * s * ux
        dy = -p.drag_lin_per_s * uy - p.drag_quad_per_m * s * uy
        self.u = (ux + (self.a_th[0] + dx) * dt, uy + (self.a_th[1] + dy) * dt)
        return self.u[0] + wind[0], self.u[1] + wind[1]
