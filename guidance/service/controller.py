"""One control tick per position sample: observer (eq. 18), law (N = 1), docs/spec.md section 12 mapping.

This is the service's use of the pure core, nothing more: ``guidance.observer.ObserverState``,
``guidance.law`` and ``guidance.mapping.setpoint_from_state`` do the math; here live only the
sample bookkeeping (dt from the samples' own ``time_boot_ms``, duplicates, gaps), the frame
change (fleet = local + origin offset; velocities and accelerations are the same vectors in both
flat-earth frames), the altitude hold and the brake. No I/O, threads or clocks.

Real velocity loops (issue 13; docs/decisions.md A1-A6): ``Shaping`` holds the service-side
measures; all default off, so a ``Controller`` without one is the paper's observer and law.
With LOCAL_POSITION_NED's measured velocity v_m (``PositionSample.vn_mps``, ``ve_mps``):

- A2 arrival braking: the law sees a goal moved toward r_hat along the same ray, so that its
  own nominal speed (eq. 14a) never exceeds sqrt(2 a_b |r_hat - r_g|), a braking profile the
  autopilot can follow (a_b = ``approach_mps2``; ``settle_s``: linear near the goal);
- A3 measured velocity: after each observer step (eq. 18 unchanged), u_hat is corrected
  toward u_m = v_m - w_av (gain ``velocity_gain_per_s`` on the innovation beyond
  ``velocity_deadband_mps``, its step within ``step_mps2`` x dt), then kept within
  ``velocity_bound_mps`` of u_m;
- A4 position bound: r_hat is kept within ``position_bound_m`` of y;
- A5 engage from the measured state: while waiting to engage (``priming()``) u_hat = u_m and the
  setpoint is v_m (velocity only), so the mode switch finds the vehicle's own velocity; the
  observer (re)starts with u_hat(0) = u_m (Thm 4 starts from 0); on engage the acceleration
  setpoint ramps from the measured acceleration to the law's at ``jerk_mps3`` (released once
  it meets it, or at once when a brake or the safety filter acts);
- A6 terminal zone: within ``terminal_m`` of the goal (measured position), nothing in range, no
  brake or safety-filter action, the velocity setpoint is min(gain D, sqrt(2 a_b D)) toward the
  goal from y (+ an integral term near it), reached at <= accel_max x dt, its feed-forward the
  reference's own plus (v_ref - v_m) / TERMINAL_TAU_S (ramped in at ``jerk_mps3``), u_hat set
  to it (the law continues from it).

Brake: the law's own D8 brake (u_hat_id = -w_av, eq. 27 tracking it), reached by handing it one
non-finite neighbour slot, so the velocity setpoint u_hat + w_av ramps down within accel_max and
stays continuous. Inactive (before engage, after a pilot override): the observer tracks with
a = 0 and the setpoint is zero velocity, velocity only (type_mask 3527: the firmware's velocity
loop stops the vehicle; a zero acceleration feed-forward would not, on the paper plant).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..geo import LocalFrame
from ..law import (
    FLAG_BRAKE,
    FLAG_SAFETY_BRAKE,
    FLAG_SAFETY_INFEASIBLE,
    FLAG_SAFETY_PROJECT,
    ControlMemory,
    Law,
    Neighbours,
)
from ..liveness import Liveness
from ..mapping import setpoint_from_state
from ..observer import ObserverState
from ..safety import GuaranteeMonitor
from .link import BRAKE, TYPE_MASK_VEL_ACCEL, TYPE_MASK_VEL_ONLY, LocalSetpoint, PositionSample

F64 = NDArray[np.float64]

FLAG_SERVICE_BRAKE = 1 << 16  # service-level brake (lost neighbour nearby, request)
FLAG_INACTIVE = 1 << 17  # not commanding (before engage / after override)
FLAG_RESTARTED = 1 << 18  # observer (re)started at this sample
FLAG_APPROACH = 1 << 19  # A2: the arrival braking profile lowered the nominal speed
FLAG_VEL_BOUND = 1 << 20  # A3: u_hat pulled to within velocity_bound_mps of the measured
FLAG_POS_BOUND = 1 << 21  # A4: r_hat pulled to within position_bound_m of y
FLAG_RAMP = 1 << 22  # A5: the acceleration setpoint is ramping in after engage
FLAG_TERMINAL = 1 << 23  # A6: terminal zone, the autopilot's velocity loop tracks toward the goal
_NO_RAMP = FLAG_BRAKE | FLAG_SAFETY_BRAKE | FLAG_SAFETY_PROJECT | FLAG_SAFETY_INFEASIBLE
TERMINAL_INT_SHARE = 0.25  # A6: the integral's share of the reference at the zone's edge
TERMINAL_INT_SPEED_MPS = 0.3  # A6: the integral acts only when the measured speed is below
TERMINAL_TAU_S = 0.5  # A6: the feed-forward's velocity-tracking time constant [s]
ACCEL_TAU_S = 0.2  # low-pass of the measured acceleration (differenced measured velocity)

_BRAKE_NEIGHBOURS = Neighbours(
    np.full((1, 1, 2), math.nan), np.full((1, 1, 2), math.nan), np.ones((1, 1), dtype=bool)
)


@dataclass(frozen=True)
class TickResult:
    """Everything one tick produced; fleet-frame vectors are (north, east)."""

    t_s: float  # sample time [s of the autopilot's boot clock]
    y_m: tuple[float, float]  # measured position, fleet frame
    down_m: float  # measured down, fleet frame
    r_hat_m: tuple[float, float]
    u_hat_mps: tuple[float, float]
    velocity_estimate_mps: tuple[float, float]  # u_hat + w_av: ground velocity, published
    u_id_mps: tuple[float, float]
    vel_sp_mps: tuple[float, float]
    acc_sp_mps2: tuple[float, float]
    setpoint: LocalSetpoint  # vehicle LOCAL_NED
    flags: int
    n_neighbours: int
    nearest_m: float
    dt_s: float
    stalled: bool = False  # no progress to the goal for a window (D21)
    stall_time_s: float = 0.0  # total time stalled (D21)
    guarantee: str = "applies"  # separation guarantee: "applies" / "does not apply: ..."


@dataclass(frozen=True)
class PositionGate:
    """Innovation gate on the own position (defaults: off). ``speed_mps``: the ground speed
    bound (velocity limit + wind + margin); ``slack_m``: estimator noise; ``unreliable_s``: a
    run of rejections this long means the own position is unreliable."""

    speed_mps: float = math.inf
    slack_m: float = math.inf
    unreliable_s: float = math.inf


@dataclass(frozen=True)
class Shaping:
    """The service-side measures for a real velocity loop (A2-A6); each 0 / inf is off.
    ``guidance.service.airframe.shaping`` builds them from the autopilot's parameters."""

    approach_mps2: float = 0.0  # A2: arrival braking budget [m/s^2]; 0: off
    settle_s: float = 0.0  # A2: and the nominal speed <= D / settle_s near the goal; 0: off
    velocity_bound_mps: float = 0.0  # A3: |u_hat - u_measured| bound [m/s]; 0: off
    velocity_gain_per_s: float = 0.0  # A3: u_hat' += L (u_measured - u_hat); 0: off
    velocity_deadband_mps: float = 0.0  # A3: only the innovation beyond this is corrected
    step_mps2: float = 0.0  # A3: the velocity setpoint's step bound / dt; 0: law.accel_max
    position_bound_m: float = 0.0  # A4: |y - r_hat| bound [m]; 0: off
    jerk_mps3: float = 0.0  # A5: acceleration setpoint ramp at engage [m/s^3]; 0: no ramp
    use_velocity: bool = False  # A3/A5: use the measured velocity, when the samples carry it
    terminal_m: float = 0.0  # A6: terminal zone radius about the goal [m] (measured y); 0: off
    terminal_gain_per_s: float = 1.0  # A6: velocity reference = gain x (goal - y), capped
    terminal_int_per_s2: float = 0.0  # A6: + this x the integral of (goal - y) near the goal


def _clip(x: float, y: float, limit: float) -> tuple[float, float, bool]:
    n = math.hypot(x, y)
    if n > limit:
        return x * limit / n, y * limit / n, True
    return x, y, False


def _t2(a: F64) -> tuple[float, float]:
    x, y = a.tolist()
    return x, y


class Controller:
    """Stateful wrapper of the pure core for one vehicle."""

    def __init__(
        self,
        law: Law,
        goal_m: tuple[float, float],
        offset_ned_m: tuple[float, float, float],
        down_target_fleet_m: float,
        alt_gain_per_s: float = 1.0,
        alt_max_mps: float = 2.0,
        gap_s: float = 0.5,
        type_mask: int = TYPE_MASK_VEL_ACCEL,
        gate: PositionGate | None = None,
        frame: LocalFrame | None = None,
        shaping: Shaping | None = None,
        priming: Callable[[], bool] | None = None,
    ) -> None:
        self.law = law
        self.goal_m = goal_m
        self.offset_ned_m = offset_ned_m
        self.frame = frame  # the autopilot's projection (geo.LocalFrame); None: local + offset
        self.down_target_fleet_m = down_target_fleet_m
        self.alt_gain_per_s = alt_gain_per_s
        self.alt_max_mps = alt_max_mps
        self.gap_s = gap_s
        self.type_mask = type_mask
        self.observer: ObserverState | None = None
        self.memory = ControlMemory.initial(1)
        self.last_ms: int | None = None
        self.counters: Counter[str] = Counter()
        self.gate = gate if gate is not None else PositionGate()
        self._last_ne: tuple[float, float] | None = None  # last accepted sample (local frame)
        self._reject_since_ms: int | None = None  # first of the current run of rejections
        self.unreliable = False  # rejections persisted longer than gate.unreliable_s
        self.shaping = shaping if shaping is not None else Shaping()
        # A5: True while waiting to engage (the setpoint then follows the measured velocity)
        self.priming = priming if priming is not None else (lambda: False)
        self._v_meas: tuple[float, float] | None = None  # last measured velocity, fleet frame
        self._a_meas = (0.0, 0.0)  # low-passed measured acceleration [m/s^2]
        self._a_prev = (0.0, 0.0)  # acceleration commanded at the previous tick
        self._ramping = True  # A5: ramp the acceleration in at the next engage
        self._v_sp_prev: tuple[float, float] | None = None  # last horizontal velocity sent
        self._terminal = False  # A6: in the terminal zone
        self._term_int = (0.0, 0.0)  # A6: integral of (goal - y) in the inner half [m s]
        self.liveness = Liveness(law, 1)  # D21
        self.guarantee = GuaranteeMonitor(law.params)
        self._guarantee_text: tuple[object, object, str] = (None, None, self.guarantee.text)
        # the latest sample's fleet-frame position (to_fleet), (sample, (n, e, d))
        self._fleet_of: tuple[PositionSample | None, tuple[float, float, float]] = (
            None, (math.nan, math.nan, math.nan))  # fmt: skip

    def to_fleet(self, s: PositionSample) -> tuple[float, float, float]:
        if s is self._fleet_of[0]:  # the geofence and the tick ask for the same sample
            return self._fleet_of[1]
        if self.frame is not None:
            out = self.frame.to_fleet(s.north_m, s.east_m, s.down_m)
        else:
            on, oe, od = self.offset_ned_m
            out = s.north_m + on, s.east_m + oe, s.down_m + od
        self._fleet_of = (s, out)
        return out

    def vertical_mps(self, local_down_m: float) -> float:
        """v_down = gain (down_target - down), clipped; the band's down in the local frame."""
        target_local = self.down_target_fleet_m - self.offset_ned_m[2]
        v = self.alt_gain_per_s * (target_local - local_down_m)
        return max(-self.alt_max_mps, min(self.alt_max_mps, v))

    def accept(self, s: PositionSample) -> float | None:
        """dt [s] from the previous sample, 0.0 to (re)start, None to drop this sample."""
        if not all(math.isfinite(x) for x in (s.north_m, s.east_m, s.down_m)):
            self.counters["nonfinite_sample"] += 1
            return None
        last = self.last_ms
        if last is None:
            return 0.0
        if s.time_boot_ms == last:
            self.counters["duplicate"] += 1
            return None
        if s.time_boot_ms < last:
            if last - s.time_boot_ms > 5000:  # the autopilot rebooted: its clock restarted
                self.counters["clock_reset"] += 1
                return 0.0
            self.counters["out_of_order"] += 1
            return None
        dt = (s.time_boot_ms - last) / 1000.0
        if dt > self.gap_s:
            self.counters["gap_restart"] += 1
            return 0.0
        if not self._reachable(s, dt):
            return None
        return dt

    def _reachable(self, s: PositionSample, dt: float) -> bool:
        """Innovation gate: the sample must lie within the disc the vehicle can have reached
        since the last accepted one (speed bound x dt + slack). A run of rejections longer
        than ``gate.unreliable_s`` marks the own position unreliable (the loop asks for hold)."""
        g, prev = self.gate, self._last_ne
        if prev is None or math.hypot(s.north_m - prev[0], s.east_m - prev[1]) <= (
            g.speed_mps * dt + g.slack_m
        ):
            self._reject_since_ms = None
            self.unreliable = False
            return True
        self.counters["gate_jump"] += 1
        if self._reject_since_ms is None:
            self._reject_since_ms = s.time_boot_ms
        elif (s.time_boot_ms - self._reject_since_ms) / 1000.0 >= g.unreliable_s:
            self.unreliable = True
        return False

    def _measured_velocity(self, s: PositionSample, dt: float) -> tuple[float, float] | None:
        """The sample's measured velocity (fleet = local axes), None without one; keeps the
        low-passed measured acceleration (difference of the velocities, ACCEL_TAU_S)."""
        if not (self.shaping.use_velocity and math.isfinite(s.vn_mps) and math.isfinite(s.ve_mps)):
            self._v_meas = None
            return None
        v = (s.vn_mps, s.ve_mps)
        prev, self._v_meas = self._v_meas, v
        if prev is None or dt <= 0.0:
            self._a_meas = (0.0, 0.0)
        else:
            k = dt / (ACCEL_TAU_S + dt)
            ax, ay = self._a_meas
            self._a_meas = (
                ax + k * ((v[0] - prev[0]) / dt - ax),
                ay + k * ((v[1] - prev[1]) / dt - ay),
            )
        return v

    def _bounded(
        self,
        ob: ObserverState,
        y: F64,
        u_m: F64 | None,
        vel_bound: float | None,
        dt: float,
        u_prev: F64 | None,
    ) -> tuple[ObserverState, int]:
        """A3 / A4: u_hat corrected toward u_m (gain L; the correction's own step within what
        accel_max x dt leaves after the observer's step, so the velocity setpoint never steps
        for it), then within the velocity bound of u_m (the guard; ``vel_bound`` overrides it:
        0 pins u_hat to u_m while priming); r_hat within the position bound of y."""
        sh, flags = self.shaping, 0
        r, u, e = ob.r_hat_m, ob.u_hat_mps, ob.e_m
        bound = sh.velocity_bound_mps if vel_bound is None else vel_bound
        if u_m is not None and sh.velocity_gain_per_s > 0.0 and vel_bound is None and dt > 0.0:
            k = min(sh.velocity_gain_per_s * dt, 1.0)
            ix, iy = u_m[0, 0] - u[0, 0], u_m[0, 1] - u[0, 1]
            bx, by, _ = _clip(ix, iy, sh.velocity_deadband_mps)
            cx, cy = k * (ix - bx), k * (iy - by)
            if u_prev is not None:
                step = math.hypot(u[0, 0] - u_prev[0, 0], u[0, 1] - u_prev[0, 1])
                limit = self.shaping.step_mps2 or self.law.params.accel_max
                cx, cy, _ = _clip(cx, cy, max(0.0, limit * dt - step))
            u = np.array([[u[0, 0] + cx, u[0, 1] + cy]])
        if u_m is not None and (bound > 0.0 or vel_bound is not None):
            dx, dy, hit = _clip(u[0, 0] - u_m[0, 0], u[0, 1] - u_m[0, 1], bound)
            if hit:
                u = np.array([[u_m[0, 0] + dx, u_m[0, 1] + dy]])
                if vel_bound is None:
                    flags |= FLAG_VEL_BOUND
                    self.counters["velocity_bound"] += 1
        if sh.position_bound_m > 0.0 and math.isfinite(e[0, 0]) and math.isfinite(e[0, 1]):
            ex, ey, hit = _clip(e[0, 0], e[0, 1], sh.position_bound_m)
            if hit:
                e = np.array([[ex, ey]])
                r = y - e
                flags |= FLAG_POS_BOUND
                self.counters["position_bound"] += 1
        if flags or u is not ob.u_hat_mps:
            ob = ObserverState(r, u, e, ob.a_mps2)
        return ob, flags

    def _approach_goal(self, r_hat: F64, goal: F64 | None = None) -> tuple[F64, int]:
        """A2: the goal the law sees, ``(1, 2)``. The law's nominal speed u_ic(D) (eq. 14a) at
        the distance D to the real goal is capped at v_b = sqrt(2 a_b D + (a_b tau)^2) - a_b tau
        (a braking profile: sqrt(2 a_b D) far out, D / tau near the goal; tau = settle_s): the
        goal is moved along the same ray to the distance u_ic^-1(v_b) < D. Direction (eq. 3)
        unchanged."""
        g = np.array([self.goal_m], dtype=np.float64) if goal is None else goal
        a_b, tau = self.shaping.approach_mps2, self.shaping.settle_s
        dx, dy = g[0, 0] - r_hat[0], g[0, 1] - r_hat[1]
        dist = math.hypot(dx, dy)
        if not ((a_b > 0.0 or tau > 0.0) and math.isfinite(dist)):
            return g, 0
        if dist <= self.law.params.goal_eps:
            return g, 0
        p, dv = self.law.params, self.law.derived
        if a_b > 0.0 and tau > 0.0:
            # sqrt(2 a_b D) far out, D / tau near the goal (exponential, not finite-time), and
            # its deceleration v dv/dD = a_b v / (v + a_b tau) < a_b everywhere between
            v_b = math.sqrt(2.0 * a_b * dist + (a_b * tau) ** 2) - a_b * tau
        elif a_b > 0.0:
            v_b = math.sqrt(2.0 * a_b * dist)
        else:
            v_b = dist / tau
        if dist > dv.R_1:
            u_ic = p.k_1 * math.tanh(dist)
        else:
            u_ic = dv.k_2 * dist**p.alpha_r
        if v_b >= u_ic:
            return g, 0
        if v_b > p.k_1 * math.tanh(dv.R_1):  # invert eq. (14a) on its branch
            d_v = math.atanh(v_b / p.k_1)
        else:
            d_v = (v_b / dv.k_2) ** (1.0 / p.alpha_r)
        d_v = min(d_v, dist)
        f = d_v / dist
        return np.array([[r_hat[0] + f * dx, r_hat[1] + f * dy]]), FLAG_APPROACH

    def _ramp(self, a: F64, flags: int, dt: float) -> tuple[F64, int]:
        """A5: after engage the acceleration setpoint moves from the previous one (the measured
        acceleration) toward the law's at jerk_mps3 x dt per tick, until it meets it."""
        j = self.shaping.jerk_mps3
        if not self._ramping or j <= 0.0 or (flags & _NO_RAMP) or (flags & FLAG_SERVICE_BRAKE):
            self._ramping = False
            return a, 0
        px, py = self._a_prev
        dx, dy, hit = _clip(float(a[0, 0]) - px, float(a[0, 1]) - py, j * dt)
        if not hit:
            self._ramping = False
            return a, 0
        return np.array([[px + dx, py + dy]]), FLAG_RAMP

    def _guarantee(self) -> str:
        """``guarantee.text``, built again only when what it is made of changed."""
        g = self.guarantee
        at, inflight, text = self._guarantee_text
        if g.at_engage is not at or g.in_flight is not inflight:
            text = g.text
            self._guarantee_text = (g.at_engage, g.in_flight, text)
        return text

    def _terminal_velocity(
        self,
        y: F64,
        v_m: tuple[float, float] | None,
        escaping: bool,
        flags: int,
        in_range: int,
        dt: float,
    ) -> tuple[float, float] | None:
        """A6: in the terminal zone (the measured position within ``terminal_m`` of the real
        goal; left beyond 1.5 x that) with nothing in range, no brake and no safety-filter
        action, the velocity setpoint (velocity only) is the linear reference
        min(gain x D, sqrt(2 a_b D)) toward the goal from y, moved from the previous setpoint
        by <= accel_max x dt; None: the law's setpoint stands."""
        sh = self.shaping
        if (
            sh.terminal_m <= 0.0
            or self._v_sp_prev is None
            or dt <= 0.0
            or in_range > 0
            or (flags & (_NO_RAMP | FLAG_SERVICE_BRAKE))
            or escaping
        ):
            self._terminal, self._term_int = False, (0.0, 0.0)
            return None
        dx, dy = self.goal_m[0] - y[0, 0], self.goal_m[1] - y[0, 1]
        dist = math.hypot(dx, dy)
        if dist > (1.5 if self._terminal else 1.0) * sh.terminal_m or not math.isfinite(dist):
            self._terminal, self._term_int = False, (0.0, 0.0)
            return None
        self._terminal = True
        speed = sh.terminal_gain_per_s * dist
        if sh.approach_mps2 > 0.0:
            speed = min(speed, math.sqrt(2.0 * sh.approach_mps2 * dist))
        f = speed / dist if dist > 0.0 else 0.0
        rx, ry = f * dx, f * dy
        if sh.terminal_int_per_s2 > 0.0:
            # integral action only near the goal and nearly still (no wind-up on the way in,
            # which overshot), its share of the reference <= INT_SHARE x gain x terminal_m: it
            # removes the steady offset a biased velocity estimate leaves (PX4 SIH: its EKF
            # velocity wanders 0.1-0.3 m/s off the truth)
            ix, iy = self._term_int
            slow = v_m is not None and math.hypot(*v_m) <= TERMINAL_INT_SPEED_MPS
            if dist <= 0.25 * sh.terminal_m and slow:
                ix, iy = ix + dx * dt, iy + dy * dt
            cap = TERMINAL_INT_SHARE * sh.terminal_gain_per_s * sh.terminal_m
            ix, iy, _ = _clip(ix, iy, cap / sh.terminal_int_per_s2)
            self._term_int = (ix, iy)
            rx, ry = rx + sh.terminal_int_per_s2 * ix, ry + sh.terminal_int_per_s2 * iy
        px, py = self._v_sp_prev
        sx, sy, _ = _clip(rx - px, ry - py, self.law.params.accel_max * dt)
        return px + sx, py + sy

    def tick(
        self,
        s: PositionSample,
        neighbours_at: Callable[[tuple[float, float]], tuple[Neighbours, bool]],
        active: bool,
        brake: bool = False,
    ) -> TickResult | None:
        """One tick. ``neighbours_at(r_hat)`` freezes the neighbour snapshot around the new
        estimate and says whether to brake (a lost neighbour may be near)."""
        dt = self.accept(s)
        if dt is None:
            return None
        self.last_ms = s.time_boot_ms
        self._last_ne = (s.north_m, s.east_m)
        n, e, d = self.to_fleet(s)
        y = np.array([[n, e]])
        w = self.law.params.w_av_vec
        v_m = self._measured_velocity(s, dt)
        u_m = None if v_m is None else np.array([[v_m[0] - w[0], v_m[1] - w[1]]])
        priming = not active and v_m is not None and self.priming()
        flags = 0
        u_prev = None if self.observer is None else self.observer.u_hat_mps
        if dt == 0.0 or self.observer is None:
            # Thm 4: r_hat(0) = y(0), u_hat(0) = 0; A5: u_hat(0) = the measured velocity
            self.observer = ObserverState.start(y, u_m)
            self.memory = ControlMemory.initial(1)
            self._ramping = True
            self._a_prev = self._a_meas
            flags |= FLAG_RESTARTED
            dt = 0.0
        else:
            self.observer = self.observer.advance(self.law, y, dt)
        ob, f_bound = self._bounded(self.observer, y, u_m, 0.0 if priming else None, dt, u_prev)
        flags |= f_bound
        self.observer = ob
        self.counters["ticks"] += 1
        r_hat = _t2(ob.r_hat_m[0])
        neighbours, lost_near = neighbours_at(r_hat)
        brake = brake or lost_near
        nb = _BRAKE_NEIGHBOURS if (brake and active) else neighbours
        goal_true = np.array([self.goal_m], dtype=np.float64)
        live = active and not brake and dt > 0.0
        goal = self.liveness.goal_for(live, ob.r_hat_m, goal_true, neighbours,
                                      s.time_boot_ms / 1e3, dt)  # fmt: skip
        escaping = not (goal[0, 0] == goal_true[0, 0] and goal[0, 1] == goal_true[0, 1])
        if not escaping:  # (array_equal, without its cost)
            goal, f_app = self._approach_goal(ob.r_hat_m[0], goal_true)  # A2
            flags |= f_app
        # else: a D21 escape, a rotated goal at the same distance (far from the goal, where the
        # A2 braking profile does not bind)
        out, mem = self.law(ob.r_hat_m, ob.u_hat_mps, ob.e_m, goal, nb, dt, self.memory)
        self.guarantee.update(active, float(out.nearest_m[0]), s.time_boot_ms / 1e3)
        self.memory = mem
        flags |= int(out.flags[0])
        if brake:
            flags |= FLAG_SERVICE_BRAKE
        a = out.accel_mps2
        v_term = None
        if not active:
            a = np.zeros((1, 2))
            flags |= FLAG_INACTIVE
            self._ramping = True
            self._a_prev = self._a_meas
            self._terminal = False
        else:
            v_term = self._terminal_velocity(y, v_m, escaping, flags, int(out.in_range[0]), dt)
            if v_term is not None:
                # A6: the reference's own acceleration as the feed-forward, reached from the
                # previous one at jerk_mps3 (no step entering the zone); u_hat is the reference
                # (the law's velocity setpoint leaving the zone continues from it)
                assert self._v_sp_prev is not None
                # + a linear velocity-tracking term on the measured velocity: a plant that
                # integrates the feed-forward (the paper's, eq. 1) follows the reference too
                vx, vy = v_m if v_m is not None else self._v_sp_prev
                ax = (v_term[0] - self._v_sp_prev[0]) / dt + (v_term[0] - vx) / TERMINAL_TAU_S
                ay = (v_term[1] - self._v_sp_prev[1]) / dt + (v_term[1] - vy) / TERMINAL_TAU_S
                ax, ay, _ = _clip(ax, ay, self.law.params.accel_max)
                a_ref = np.array([[ax, ay]])
                self._ramping = True
                a, _ = self._ramp(a_ref, flags, dt)
                self._ramping = True  # leaving the zone, the law's acceleration ramps in (A5)
                flags |= FLAG_TERMINAL
                ob = ObserverState(ob.r_hat_m, np.array([[v_term[0] - w[0], v_term[1] - w[1]]]),
                                   ob.e_m, ob.a_mps2)  # fmt: skip
            else:
                a, f_ramp = self._ramp(a, flags, dt)
                flags |= f_ramp
            self._a_prev = (float(a[0, 0]), float(a[0, 1]))
        self.observer = ob.with_command(a)
        v_sp, a_sp = setpoint_from_state(ob.u_hat_mps, a, w)
        self._v_sp_prev = (float(v_sp[0, 0]), float(v_sp[0, 1])) if active else None
        vz = self.vertical_mps(s.down_m)
        vel_sp, acc_sp = _t2(v_sp[0]), _t2(a_sp[0])
        if active:
            sp = LocalSetpoint(
                (vel_sp[0], vel_sp[1], vz),
                (acc_sp[0], acc_sp[1], 0.0),
                self.type_mask,
            )
        elif priming and v_m is not None:
            # A5: the vehicle's own velocity, so the switch to OFFBOARD / GUIDED is no step
            sp = LocalSetpoint((v_m[0], v_m[1], vz), (0.0, 0.0, 0.0), TYPE_MASK_VEL_ONLY)
        else:
            # velocity only: the firmware's velocity loop holds it (see link.BRAKE)
            sp = LocalSetpoint((0.0, 0.0, vz), (0.0, 0.0, 0.0), TYPE_MASK_VEL_ONLY)
        if not sp.finite():  # NaN never leaves: the D8 brake already acted; be sure
            self.counters["nonfinite_setpoint"] += 1
            sp = BRAKE
            flags |= FLAG_BRAKE
        u_hat = _t2(ob.u_hat_mps[0])
        return TickResult(
            t_s=s.time_boot_ms / 1000.0,
            y_m=(n, e),
            down_m=d,
            r_hat_m=r_hat,
            u_hat_mps=u_hat,
            velocity_estimate_mps=(u_hat[0] + w[0], u_hat[1] + w[1]),
            u_id_mps=_t2(out.u_id_mps[0]),
            vel_sp_mps=vel_sp,
            acc_sp_mps2=acc_sp,
            setpoint=sp,
            flags=flags,
            n_neighbours=int(out.in_range[0]) if not brake else 0,
            nearest_m=float(out.nearest_m[0]),
            dt_s=dt,
            stalled=bool(self.liveness.stalled[0]),
            stall_time_s=float(self.liveness.stall_time_s[0]),
            guarantee=self._guarantee(),
        )
