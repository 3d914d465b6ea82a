"""The law meets a real velocity loop (issue 13, deliverables 4 and 6a; docs/decisions.md A1-A5):
the airframe's limits from its parameters (guidance.service.airframe) and the controller's
service-side measures (guidance.service.controller.Shaping), against a plant that is not the
paper's: an autopilot velocity loop (P gain, acceleration feed-forward, acceleration and speed
limits, like PX4's MPC_* / ArduCopter's WPNAV_* shaping), fed LOCAL_POSITION_NED-like samples
with its measured velocity. Each test runs the paper's controller too where that shows the
defect the measure removes, so the assertion could fail."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

from guidance.law import Neighbours, make_law
from guidance.params import LawParams, validate
from guidance.service.airframe import (
    ARDUPILOT_PARAMS,
    PX4_PARAMS,
    AirframeLimits,
    AirframeOptions,
    limit_law,
    limits_from_params,
    read_limits,
    shaping,
)
from guidance.service.controller import (
    FLAG_APPROACH,
    FLAG_INACTIVE,
    FLAG_RAMP,
    FLAG_TERMINAL,
    Controller,
    Shaping,
    TickResult,
)
from guidance.service.link import TYPE_MASK_VEL_ONLY, PositionSample

# the law at the scale of tests/sitl (conftest.LAW)
SITL_LAW = LawParams(
    d_m=3.0, eps_s=1.0, delta_e=4.0, d_s=12.0, R_c=26.0, d_r=13.0, k_1=5.0, speed_max=8.0,
    velocity_max=10.0, accel_max=6.0, u_ide0_max=6.0, w_av=(0.0, 0.0), delta_w=0.5,
)  # fmt: skip
PX4_DEFAULTS = {"MPC_XY_VEL_MAX": 12.0, "MPC_ACC_HOR": 3.0, "MPC_ACC_HOR_MAX": 5.0,
                "MPC_TILTMAX_AIR": 45.0, "MPC_JERK_AUTO": 4.0}  # fmt: skip
AP_DEFAULTS = {"WPNAV_SPEED": 1000.0, "WPNAV_ACCEL": 250.0, "ANGLE_MAX": 3000.0,
               "PSC_JERK_XY": 5.0}  # fmt: skip
DT = 0.02


def no_neighbours(r: tuple[float, float]) -> tuple[Neighbours, bool]:
    return Neighbours.empty(1), False


# --- airframe.py: parameters -> limits -> the law's limits --------------------------------------


def test_px4_limits_from_its_parameters() -> None:
    lim = limits_from_params("px4", PX4_DEFAULTS)
    assert lim.speed_mps == 12.0 and lim.accel_mps2 == 5.0  # g tan 45 = 9.8 > MPC_ACC_HOR_MAX
    assert lim.approach_mps2 == 3.0 and lim.jerk_mps3 == 4.0
    tilted = limits_from_params("px4", {**PX4_DEFAULTS, "MPC_TILTMAX_AIR": 20.0})
    assert tilted.accel_mps2 == pytest.approx(9.80665 * math.tan(math.radians(20.0)))


def test_ardupilot_limits_from_its_parameters_in_their_units() -> None:
    lim = limits_from_params("ardupilot", AP_DEFAULTS)
    assert lim.speed_mps == 10.0 and lim.accel_mps2 == 2.5 and lim.jerk_mps3 == 5.0
    lean = limits_from_params("ardupilot", {**AP_DEFAULTS, "WPNAV_ACCEL": 900.0, "ANGLE_MAX": 1500})
    assert lean.accel_mps2 == pytest.approx(9.80665 * math.tan(math.radians(15.0)))


def test_missing_or_unusable_parameters_leave_the_law_alone() -> None:
    lim = limits_from_params("px4", {"MPC_XY_VEL_MAX": -1.0})
    assert math.isinf(lim.speed_mps) and math.isinf(lim.accel_mps2) and math.isnan(lim.jerk_mps3)
    assert limit_law(SITL_LAW, lim, AirframeOptions()) == SITL_LAW
    assert limit_law(SITL_LAW, AirframeLimits("other"), AirframeOptions()) == SITL_LAW


def test_law_limits_are_lowered_never_raised_and_still_validate() -> None:
    opt = AirframeOptions()
    ap = limit_law(SITL_LAW, limits_from_params("ardupilot", AP_DEFAULTS), opt)
    assert ap.accel_max == pytest.approx(0.9 * 2.5) and ap.udot_max == ap.accel_max
    assert ap.velocity_max == 10.0 and ap.speed_max == 8.0  # WPNAV_SPEED 10 m/s: not raised
    slow = limit_law(
        SITL_LAW, limits_from_params("px4", {**PX4_DEFAULTS, "MPC_XY_VEL_MAX": 6}), opt
    )
    assert slow.velocity_max == 6.0 and slow.speed_max == 6.0 and slow.accel_max == 4.5
    fast = limit_law(LawParams(accel_max=1.0), limits_from_params("px4", PX4_DEFAULTS), opt)
    assert fast.accel_max == 1.0  # the configured limit is lower: kept
    for p in (ap, slow, fast):
        validate(p)  # the same law, other parameters: every rule still holds
    sh = shaping(ap, limits_from_params("ardupilot", AP_DEFAULTS), opt)
    assert sh.approach_mps2 == pytest.approx(0.5 * ap.accel_max) and sh.jerk_mps3 == 5.0
    assert sh.position_bound_m == 0.5 * SITL_LAW.delta_e


def test_read_limits_asks_for_all_at_once_and_retries_the_missing() -> None:
    """A fake parameter protocol: the first request of each name is lost, MPC_JERK_AUTO is not
    known; the others come on the retry, the unknown one is left out, the wait is bounded."""
    t = [0.0]
    answered: dict[str, float] = {}
    asked: list[str] = []

    def request(name: str) -> None:
        asked.append(name)
        if asked.count(name) >= 2 and name != "MPC_JERK_AUTO":
            answered[name] = PX4_DEFAULTS[name]

    def wait(cond: object, timeout_s: float) -> bool:
        t[0] += timeout_s
        return bool(cond())  # type: ignore[operator]

    lim = read_limits("px4", request, answered, wait, lambda: t[0], 2.0)
    assert set(asked) == set(PX4_PARAMS) and asked.count("MPC_XY_VEL_MAX") == 2
    assert lim.params == {k: v for k, v in PX4_DEFAULTS.items() if k != "MPC_JERK_AUTO"}
    assert math.isnan(lim.jerk_mps3) and lim.accel_mps2 == 5.0
    assert t[0] == pytest.approx(2.0)
    assert read_limits("other", request, {}, wait, lambda: t[0], 2.0).params == {}
    assert set(ARDUPILOT_PARAMS) == set(AP_DEFAULTS)


# --- the controller against a real velocity loop ------------------------------------------------


@dataclass
class VelocityLoop:
    """An autopilot's horizontal velocity loop: a = a_ff + K (v_sp - v), |a| <= accel_mps2,
    |v| <= speed_mps (velocity-only setpoints: a_ff = 0); LOCAL_POSITION_NED from it."""

    accel_mps2: float
    speed_mps: float = 10.0
    gain_per_s: float = 1.8  # PX4 MPC_XY_VEL_P_ACC's default
    jerk_mps3: float = math.inf  # ArduCopter's shaping: the acceleration moves this fast
    lag_s: float = 0.0  # and reaches the vehicle with this first-order lag
    pos: np.ndarray = field(default_factory=lambda: np.zeros(2))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(2))
    cmd: np.ndarray = field(default_factory=lambda: np.zeros(2))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(2))
    # the estimator's velocity error: the loop controls, and the sample reports, vel + bias
    # (PX4 SIH: its EKF velocity wanders 0.1-0.3 m/s off the truth while it hovers)
    bias: np.ndarray = field(default_factory=lambda: np.zeros(2))
    t_ms: int = 1000

    def sample(self) -> PositionSample:
        v = self.vel + self.bias
        return PositionSample(self.t_ms, float(self.pos[0]), float(self.pos[1]), -10.0, 0.0,
                              float(v[0]), float(v[1]), 0.0)  # fmt: skip

    def step(self, r: TickResult, follow: bool = True) -> None:
        sp = r.setpoint
        a_ff = np.zeros(2) if sp.type_mask == TYPE_MASK_VEL_ONLY else np.array(sp.acc_ned_mps2[:2])
        v_est: np.ndarray = self.vel + self.bias
        a = a_ff + self.gain_per_s * (np.array(sp.vel_ned_mps[:2]) - v_est) if follow else 0
        n = float(np.hypot(*a)) if follow else 0.0
        if follow and n > self.accel_mps2:
            a = a * self.accel_mps2 / n
        dc = a - self.cmd  # the shaped acceleration: jerk-limited, then lagged
        if np.hypot(*dc) > self.jerk_mps3 * DT:
            dc = dc * self.jerk_mps3 * DT / np.hypot(*dc)
        self.cmd = self.cmd + dc
        self.acc = self.acc + (self.cmd - self.acc) * (DT / max(self.lag_s, DT))
        a = self.acc
        self.vel = self.vel + DT * a
        sn = float(np.hypot(*self.vel))
        if sn > self.speed_mps:
            self.vel = self.vel * self.speed_mps / sn
        self.pos = self.pos + DT * self.vel
        self.t_ms += int(DT * 1000)


def fly(
    ctl: Controller, plant: VelocityLoop, goal: tuple[float, float], n: int
) -> dict[str, float]:
    """Fly n ticks; the figures the SITL tests take from the truth."""
    g = np.array(goal)
    u = (g - plant.pos) / np.hypot(*(g - plant.pos))
    worst_e, over, worst_v = 0.0, 0.0, 0.0
    for _ in range(n):
        r = ctl.tick(plant.sample(), no_neighbours, active=True)
        assert r is not None
        worst_e = max(worst_e, math.hypot(r.y_m[0] - r.r_hat_m[0], r.y_m[1] - r.r_hat_m[1]))
        worst_v = max(worst_v, float(np.hypot(*(np.array(r.u_hat_mps) - plant.vel))))
        over = max(over, float((plant.pos - g) @ u))
        plant.step(r)
    return {"max_e_m": worst_e, "overshoot_m": over, "final_m": float(np.hypot(*(plant.pos - g))),
            "max_vel_err_mps": worst_v}  # fmt: skip


def controller(law: LawParams, sh: Shaping | None, goal: tuple[float, float]) -> Controller:
    return Controller(make_law(law), goal, (0.0, 0.0, 0.0), -10.0, shaping=sh)


@pytest.mark.parametrize(
    ("kind", "params", "plant_accel"), [("px4", PX4_DEFAULTS, 5.0), ("ardupilot", AP_DEFAULTS, 2.5)]
)
def test_arrival_without_overshoot_and_observer_within_its_bound(
    kind: str, params: dict[str, float], plant_accel: float
) -> None:
    """A1-A4 on a velocity loop that follows at most the airframe's acceleration: the paper's
    controller (accel_max 6 m/s^2, the tanh profile) overshoots and its observer leaves the
    velocity it cannot follow behind; with the airframe's limits and the measures the arrival
    is within Delta_e, overshoot <= 0.5 m, |y - r_hat| < delta_e (the issue's must-show)."""
    goal = (60.0, 20.0)
    paper = fly(controller(SITL_LAW, None, goal), VelocityLoop(plant_accel), goal, 2500)
    assert paper["overshoot_m"] > 0.5 or paper["max_vel_err_mps"] > SITL_LAW.delta_e, paper
    lim, opt = limits_from_params(kind, params), AirframeOptions()
    law = limit_law(SITL_LAW, lim, opt)
    ours = fly(
        controller(law, shaping(law, lim, opt, SITL_LAW), goal),
        VelocityLoop(plant_accel),
        goal,
        2500,
    )
    assert ours["overshoot_m"] <= 0.5, ours
    assert ours["final_m"] <= SITL_LAW.Delta_e, ours
    assert ours["max_e_m"] < SITL_LAW.delta_e and ours["max_vel_err_mps"] < SITL_LAW.delta_e, ours


def test_no_hunting_at_the_goal_on_a_jerk_limited_loop() -> None:
    """A3's ArduCopter setting (half the gain, innovation beyond 0.4 m/s): a full-gain
    correction closes eq. (27)'s finite-time tracking around a jerk-limited, lagging loop and
    hunts at the goal (seen on ArduCopter SITL: +-0.7 m/s at +-accel_max); this one settles."""
    lim, opt = limits_from_params("ardupilot", AP_DEFAULTS), AirframeOptions()
    law = limit_law(SITL_LAW, lim, opt)
    goal = (40.0, 0.0)
    speeds = {}
    for name, sh in (
        ("full", replace(shaping(law, lim, opt, SITL_LAW), velocity_gain_per_s=10.0,
                         velocity_deadband_mps=0.0)),
        ("ardupilot", shaping(law, lim, opt, SITL_LAW)),
    ):  # fmt: skip
        plant = VelocityLoop(2.5, gain_per_s=2.0, jerk_mps3=5.0, lag_s=0.2)
        c = controller(law, sh, goal)
        tail = []
        for k in range(3000):
            r = c.tick(plant.sample(), no_neighbours, active=True)
            assert r is not None
            plant.step(r)
            if k >= 2500:
                tail.append(float(np.hypot(*plant.vel)))
        speeds[name] = max(tail)
    assert speeds["full"] > 0.3 and speeds["ardupilot"] < 0.05, speeds


def test_terminal_zone_removes_the_offset_of_a_biased_velocity_loop_without_steps() -> None:
    """A6 (PX4's setting): within terminal_m of the goal the velocity setpoint is a linear
    reference toward the goal from the measured position (with integral action near it), so
    a loop that controls a biased velocity estimate still ends on the goal; without the
    integral it stops bias / gain short; a plant that only integrates the feed-forward (the
    paper's) arrives too. The velocity setpoint moves by <= accel_max x dt per tick and, at
    the zone's edge, its acceleration by <= jerk x dt."""
    lim, opt = limits_from_params("px4", PX4_DEFAULTS), AirframeOptions()
    law = limit_law(SITL_LAW, lim, opt)
    base = shaping(law, lim, opt, SITL_LAW)
    assert base.terminal_m == 2.0 and base.terminal_int_per_s2 > 0.0
    assert shaping(law, limits_from_params("ardupilot", AP_DEFAULTS), opt, SITL_LAW).terminal_m == 0
    goal, bias = (40.0, 0.0), np.array([-0.25, 0.1])
    out: dict[str, dict[str, float]] = {}
    for name, sh in (("a6", base), ("no_int", replace(base, terminal_int_per_s2=0.0))):
        plant = VelocityLoop(5.0, bias=bias.copy())
        c = controller(law, sh, goal)
        prev: TickResult | None = None
        dv = da = 0.0
        term = 0
        for _ in range(2000):
            r = c.tick(plant.sample(), no_neighbours, active=True)
            assert r is not None
            term += bool(r.flags & FLAG_TERMINAL)
            if prev is not None:
                dv = max(dv, math.dist(r.vel_sp_mps, prev.vel_sp_mps) / (law.accel_max * DT))
                if (r.flags ^ prev.flags) & FLAG_TERMINAL:  # entering: the feed-forward ramps
                    da = max(da, math.dist(r.acc_sp_mps2, prev.acc_sp_mps2) / (sh.jerk_mps3 * DT))
            prev = r
            plant.step(r)
        out[name] = {"final_m": float(np.hypot(*(plant.pos - goal))), "dv": dv, "da": da,
                     "terminal_ticks": term}  # fmt: skip
    # the paper's plant (eq. 1: the feed-forward integrated, no velocity loop; fts-sim "paper")
    paper = VelocityLoop(5.0, gain_per_s=0.0)
    c = controller(law, base, goal)
    for _ in range(2000):
        r = c.tick(paper.sample(), no_neighbours, active=True)
        assert r is not None
        paper.step(r)
    assert float(np.hypot(*(paper.pos - goal))) < 0.05, paper.pos
    a6, no_int = out["a6"], out["no_int"]
    assert a6["terminal_ticks"] > 1000 and a6["final_m"] < 0.05, out
    assert no_int["final_m"] > 0.2, out  # |bias| / gain = 0.27 m
    # no step: the velocity setpoint within accel_max x dt per tick all along (5 % rounding),
    # the acceleration feed-forward within jerk x dt at the zone's edge
    assert a6["dv"] <= 1.05 and 0.0 < a6["da"] <= 1.05, out


def test_terminal_zone_yields_to_the_law_when_a_neighbour_is_in_range() -> None:
    """A6 acts only with nothing in range (the law's collision avoidance decides otherwise)."""
    lim, opt = limits_from_params("px4", PX4_DEFAULTS), AirframeOptions()
    law = limit_law(SITL_LAW, lim, opt)
    c = controller(law, shaping(law, lim, opt, SITL_LAW), (1.0, 0.0))
    near = Neighbours(np.array([[[1.0, 15.0]]]), np.zeros((1, 1, 2)), np.ones((1, 1), dtype=bool))
    plant = VelocityLoop(5.0)
    for k in range(200):
        r = c.tick(plant.sample(), lambda _r: (near, False), active=True)
        assert r is not None and r.n_neighbours == 1
        assert not r.flags & FLAG_TERMINAL, (k, r.flags)
        plant.step(r)
    flags = 0
    for _ in range(500):  # alone again: back to the goal, and the zone takes over
        r = c.tick(plant.sample(), no_neighbours, active=True)
        assert r is not None
        flags |= r.flags
        plant.step(r)
    assert flags & FLAG_TERMINAL


def test_approach_goal_caps_the_nominal_speed_at_the_braking_profile() -> None:
    """A2: the law's u_ic at the moved goal equals sqrt(2 a_b D) where that is lower (with
    settle_s: sqrt(2 a_b D + (a_b tau)^2) - a_b tau), along the same ray; far out (and off)
    the goal is the real one."""
    law = make_law(SITL_LAW)
    c = Controller(law, (10.0, 0.0), (0.0, 0.0, 0.0), -10.0, shaping=Shaping(approach_mps2=1.0))
    for dist in (0.3, 1.0, 2.0, 5.0):
        g, f = c._approach_goal(np.array([10.0 - dist, 0.0]))
        assert f == FLAG_APPROACH and g[0, 1] == 0.0 and 10.0 - dist < g[0, 0] < 10.0
        d_v = g[0, 0] - (10.0 - dist)
        p, dv = law.params, law.derived
        u_ic = p.k_1 * math.tanh(d_v) if d_v > dv.R_1 else dv.k_2 * d_v**p.alpha_r
        assert u_ic == pytest.approx(math.sqrt(2.0 * dist), rel=1e-9)
    s2 = Controller(law, (10.0, 0.0), (0.0, 0.0, 0.0), -10.0,
                    shaping=Shaping(approach_mps2=1.0, settle_s=0.5))  # fmt: skip
    for dist in (0.05, 0.3, 2.0):  # near the goal ~ D / settle_s: exponential, gentler
        g, f = s2._approach_goal(np.array([10.0 - dist, 0.0]))
        d_v = g[0, 0] - (10.0 - dist)
        u_ic = p.k_1 * math.tanh(d_v) if d_v > dv.R_1 else dv.k_2 * d_v**p.alpha_r
        assert u_ic == pytest.approx(math.sqrt(2.0 * dist + 0.25) - 0.5, rel=1e-9)
        assert u_ic < min(math.sqrt(2.0 * dist), dist / 0.5)
    g, f = c._approach_goal(np.array([-40.0, 0.0]))  # 50 m: k_1 tanh 50 = 5 < sqrt(100)
    assert f == 0 and tuple(g[0]) == (10.0, 0.0)
    off = Controller(law, (10.0, 0.0), (0.0, 0.0, 0.0), -10.0)
    assert off._approach_goal(np.array([9.0, 0.0]))[1] == 0


# --- A5: engage from the vehicle's state ------------------------------------------------------


def test_engage_while_moving_has_no_setpoint_step() -> None:
    """The vehicle flies 4 m/s away from its goal (an RTL) when the service starts: waiting to
    engage the setpoint is its own velocity (velocity only); at engage the velocity setpoint
    moves by <= accel_max x dt per tick from it and the acceleration ramps in at jerk x dt.
    The paper's start (u_hat(0) = 0, zero-velocity setpoint) steps by the full 4 m/s."""
    law = limit_law(SITL_LAW, limits_from_params("px4", PX4_DEFAULTS), AirframeOptions())
    sh = shaping(law, limits_from_params("px4", PX4_DEFAULTS), AirframeOptions(), SITL_LAW)
    engaged = [False]
    for measures in (False, True):
        plant = VelocityLoop(5.0, vel=np.array([-4.0, 0.0]))
        c = Controller(make_law(law), (60.0, 0.0), (0.0, 0.0, 0.0), -10.0,
                       shaping=sh if measures else None,
                       priming=(lambda: True) if measures else None)  # fmt: skip
        prev_v = np.array([-4.0, 0.0])  # what the vehicle flies before the service
        prev_a = np.zeros(2)
        steps_v, steps_a, ramped, first_err = [], [], False, math.nan
        for k in range(400):
            active = k >= 50
            engaged[0] = active
            r = c.tick(plant.sample(), no_neighbours, active)
            assert r is not None
            v = np.array(r.setpoint.vel_ned_mps[:2])
            a = np.array(r.setpoint.acc_ned_mps2[:2])
            if not active:
                assert r.flags & FLAG_INACTIVE
                if measures:
                    assert r.setpoint.type_mask == TYPE_MASK_VEL_ONLY
            if k == 50:  # the first command against what the vehicle flies at the switch
                first_err = float(np.hypot(*(v - plant.vel)))
            if k >= 49:  # the last command before engage and every one after
                steps_v.append(float(np.hypot(*(v - prev_v))))
                if r.flags & FLAG_RAMP or not active:
                    steps_a.append(float(np.hypot(*(a - prev_a))))
            ramped |= bool(r.flags & FLAG_RAMP)
            prev_v, prev_a = v, a
            plant.step(r, follow=active or measures)  # before engage: the vehicle's own RTL
        if not measures:
            assert first_err > 3.0, first_err  # the issue: 4 m/s -> 0
            continue
        assert ramped
        # the configured accel_max x dt (the airframe's is lower; A3's correction uses the rest)
        assert first_err <= SITL_LAW.accel_max * DT, first_err
        assert max(steps_v) <= SITL_LAW.accel_max * DT + 1e-9, max(steps_v)
        assert len(steps_a) > 10 and max(steps_a) <= sh.jerk_mps3 * DT + 1e-9, steps_a
        assert plant.vel[0] > 2.0  # and it turned round toward the goal


def test_observer_stays_bound_to_the_measurements_through_a_position_jump() -> None:
    """A3 / A4 against the issue's failure: whatever the position does (here a 50 m jump for
    1 s, then back), |y - r_hat| <= position_bound_m and |u_hat - u_measured| <= the velocity
    bound at every tick, counted; the paper's observer leaves both (|e| 50 m, |u_hat - u_m| 2.5 m/s)."""
    lim, opt = limits_from_params("px4", PX4_DEFAULTS), AirframeOptions()
    law = limit_law(SITL_LAW, lim, opt)
    worst = {}
    for name, sh in (("paper", None), ("ours", shaping(law, lim, opt, SITL_LAW))):
        plant = VelocityLoop(5.0)
        c = controller(law, sh, (60.0, 0.0))
        e_max = du_max = 0.0
        for k in range(600):
            s = plant.sample()
            if 300 <= k < 350:
                s = PositionSample(s.time_boot_ms, s.north_m + 50.0, s.east_m, s.down_m, 0.0,
                                   s.vn_mps, s.ve_mps, 0.0)  # fmt: skip
            r = c.tick(s, no_neighbours, active=True)
            assert r is not None
            e_max = max(e_max, math.hypot(r.y_m[0] - r.r_hat_m[0], r.y_m[1] - r.r_hat_m[1]))
            du_max = max(du_max, math.hypot(r.u_hat_mps[0] - s.vn_mps, r.u_hat_mps[1] - s.ve_mps))
            plant.step(r)
        worst[name] = (e_max, du_max, c.counters["position_bound"], c.counters["velocity_bound"])
    assert worst["paper"][0] > 40.0 and worst["paper"][1] > 1.5, worst
    e_max, du_max, n_pos, _ = worst["ours"]
    assert e_max <= 0.5 * SITL_LAW.delta_e + 1e-9 and du_max <= 1.5 + 1e-9 and n_pos > 0, worst
