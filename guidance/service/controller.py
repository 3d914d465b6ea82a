"""One control tick per position sample: observer (eq. 18), law (N = 1), docs/spec.md section 12 mapping.

This is the service's use of the pure core, nothing more: ``guidance.observer.ObserverState``,
``guidance.law`` and ``guidance.mapping.setpoint_from_state`` do the math; here live only the
sample bookkeeping (dt from the samples' own ``time_boot_ms``, duplicates, gaps), the frame
change (fleet = local + origin offset; velocities and accelerations are the same vectors in both
flat-earth frames), the altitude hold and the brake. No I/O, threads or clocks.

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

from ..law import FLAG_BRAKE, ControlMemory, Law, Neighbours
from ..liveness import Liveness
from ..mapping import setpoint_from_state
from ..observer import ObserverState
from ..safety import GuaranteeMonitor
from .link import BRAKE, TYPE_MASK_VEL_ACCEL, TYPE_MASK_VEL_ONLY, LocalSetpoint, PositionSample

F64 = NDArray[np.float64]

FLAG_SERVICE_BRAKE = 1 << 16  # service-level brake (lost neighbour nearby, request)
FLAG_INACTIVE = 1 << 17  # not commanding (before engage / after override)
FLAG_RESTARTED = 1 << 18  # observer (re)started at this sample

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


def _t2(a: F64) -> tuple[float, float]:
    return float(a[0]), float(a[1])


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
    ) -> None:
        self.law = law
        self.goal_m = goal_m
        self.offset_ned_m = offset_ned_m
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
        self.liveness = Liveness(law, 1)  # D21
        self.guarantee = GuaranteeMonitor(law.params)

    def to_fleet(self, s: PositionSample) -> tuple[float, float, float]:
        on, oe, od = self.offset_ned_m
        return s.north_m + on, s.east_m + oe, s.down_m + od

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
        flags = 0
        if dt == 0.0 or self.observer is None:
            self.observer = ObserverState.start(y)  # Thm 4: r_hat(0) = y(0), u_hat(0) = 0
            self.memory = ControlMemory.initial(1)
            flags |= FLAG_RESTARTED
            dt = 0.0
        else:
            self.observer = self.observer.advance(self.law, y, dt)
        ob = self.observer
        self.counters["ticks"] += 1
        neighbours, lost_near = neighbours_at(_t2(ob.r_hat_m[0]))
        brake = brake or lost_near
        nb = _BRAKE_NEIGHBOURS if (brake and active) else neighbours
        goal = np.array([self.goal_m], dtype=np.float64)
        live = active and not brake and dt > 0.0
        goal = self.liveness.goal_for(live, ob.r_hat_m, goal, neighbours, s.time_boot_ms / 1e3, dt)
        out, mem = self.law(ob.r_hat_m, ob.u_hat_mps, ob.e_m, goal, nb, dt, self.memory)
        self.guarantee.update(active, float(out.nearest_m[0]), s.time_boot_ms / 1e3)
        self.memory = mem
        flags |= int(out.flags[0])
        if brake:
            flags |= FLAG_SERVICE_BRAKE
        a = out.accel_mps2
        if not active:
            a = np.zeros((1, 2))
            flags |= FLAG_INACTIVE
        self.observer = ob.with_command(a)
        v_sp, a_sp = setpoint_from_state(ob.u_hat_mps, a, self.law.params.w_av_vec)
        vz = self.vertical_mps(s.down_m)
        if active:
            sp = LocalSetpoint(
                (float(v_sp[0, 0]), float(v_sp[0, 1]), vz),
                (float(a_sp[0, 0]), float(a_sp[0, 1]), 0.0),
                self.type_mask,
            )
        else:
            # velocity only: the firmware's velocity loop holds it (see link.BRAKE)
            sp = LocalSetpoint((0.0, 0.0, vz), (0.0, 0.0, 0.0), TYPE_MASK_VEL_ONLY)
        if not sp.finite():  # NaN never leaves: the D8 brake already acted; be sure
            self.counters["nonfinite_setpoint"] += 1
            sp = BRAKE
            flags |= FLAG_BRAKE
        w = self.law.params.w_av_vec
        u_hat = _t2(ob.u_hat_mps[0])
        return TickResult(
            t_s=s.time_boot_ms / 1000.0,
            y_m=(n, e),
            down_m=d,
            r_hat_m=_t2(ob.r_hat_m[0]),
            u_hat_mps=u_hat,
            velocity_estimate_mps=(u_hat[0] + w[0], u_hat[1] + w[1]),
            u_id_mps=_t2(out.u_id_mps[0]),
            vel_sp_mps=_t2(v_sp[0]),
            acc_sp_mps2=_t2(a_sp[0]),
            setpoint=sp,
            flags=flags,
            n_neighbours=int(out.in_range[0]) if not brake else 0,
            nearest_m=float(out.nearest_m[0]),
            dt_s=dt,
            stalled=bool(self.liveness.stalled[0]),
            stall_time_s=float(self.liveness.stall_time_s[0]),
            guarantee=self.guarantee.text,
        )
