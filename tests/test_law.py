"""The law is the paper's: closed forms, joints, soft-min, safety derivative, deadlock rule,
guards at every singular point, and one implementation for a vehicle and a fleet."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from guidance.law import (
    FLAG_ACCEL_SATURATED,
    FLAG_COINCIDENT,
    FLAG_DEADLOCK_RULE,
    FLAG_DEN_FLOORED,
    FLAG_NONFINITE_NEIGHBOUR,
    FLAG_NONFINITE_SELF,
    FLAG_SPEED_SATURATED,
    FLAG_VELOCITY_SATURATED,
    ControlMemory,
    Law,
    Neighbours,
    bump,
    flag_names,
    make_law,
    nominal_speed,
    softmin_push,
    softmin_value,
    softplus,
    warm_up,
)
from guidance.params import LawParams

from . import law_golden
from .conftest import rot

Z = np.zeros((1, 2))


def one(law: Law, r, goal, nbr_pos=(), nbr_vel=(), u_hat=None, e=None, dt=0.02, memory=None):
    """Evaluate the law for one agent; returns the LawOutput and memory."""
    r = np.asarray(r, float).reshape(1, 2)
    k = len(nbr_pos)
    pos = np.asarray(nbr_pos, float).reshape(1, k, 2)
    vel = np.asarray(nbr_vel, float).reshape(1, k, 2) if k else np.zeros((1, 0, 2))
    nb = Neighbours(pos, vel, np.ones((1, k), bool))
    u = Z if u_hat is None else np.asarray(u_hat, float).reshape(1, 2)
    ee = Z if e is None else np.asarray(e, float).reshape(1, 2)
    mem = ControlMemory.initial(1) if memory is None else memory
    return law(r, u, ee, np.asarray(goal, float).reshape(1, 2), nb, dt, mem)


# ---- eq. (5): the bump is C^1 -----------------------------------------------------------------


def test_bump_is_c1(law: Law) -> None:
    c = law.c
    h = 1e-6
    assert bump(c.d_r, c) == pytest.approx(1.0, abs=1e-9)
    assert bump(c.R_c, c) == pytest.approx(0.0, abs=1e-9)
    for x in (c.d_r, c.R_c):  # both end slopes 0, from each side
        left = (bump(x, c) - bump(x - h, c)) / h
        right = (bump(x + h, c) - bump(x, c)) / h
        assert left == pytest.approx(0.0, abs=1e-5)
        assert right == pytest.approx(0.0, abs=1e-5)
    d = np.linspace(0.0, 150.0, 3001)
    s = np.array([bump(x, c) for x in d])
    assert np.all((s >= -1e-12) & (s <= 1 + 1e-12))
    assert np.all(np.diff(s) <= 1e-12)  # monotone non-increasing
    assert bump(0.5 * (c.d_r + c.R_c), c) == pytest.approx(0.5)


# ---- eq. (14a): u_ic is C^1 at R_1 ------------------------------------------------------------


def test_nominal_speed_is_c1_at_R1(law: Law) -> None:
    c = law.c
    h = 1e-7
    r1 = c.R_1
    assert nominal_speed(r1 - 1e-12, c) == pytest.approx(nominal_speed(r1 + 1e-12, c), rel=1e-9)
    left = (nominal_speed(r1, c) - nominal_speed(r1 - h, c)) / h
    right = (nominal_speed(r1 + h, c) - nominal_speed(r1, c)) / h
    assert left == pytest.approx(right, rel=1e-4)
    assert nominal_speed(0.0, c) == 0.0
    assert nominal_speed(1e6, c) == pytest.approx(c.k_1)


# ---- soft-min (eq. 39) and softplus (eq. 24) --------------------------------------------------


@settings(deadline=None)  # the first example compiles the function
@given(
    st.lists(st.floats(-1e3, 1e3), min_size=1, max_size=200),
    st.sampled_from([1.0, 20.0, 1e3, 1e4]),
)
def test_softmin_bounds_and_no_overflow(values: list[float], mu: float) -> None:
    m, acc = math.inf, 0.0
    for v in values:
        m, acc = softmin_push(m, acc, v, mu)
    s = softmin_value(m, acc, mu)
    true_min = min(values)
    assert math.isfinite(s)
    assert true_min - math.log(len(values)) / mu - 1e-9 <= s <= true_min + 1e-9


@settings(deadline=None)  # the first example compiles the function
@given(st.floats(-1e4, 1e4), st.sampled_from([1.0, 20.0, 1e4]))
def test_softplus_stable(x: float, mu: float) -> None:
    y = softplus(x, mu)
    assert math.isfinite(y)
    assert max(x, 0.0) <= y <= max(x, 0.0) + math.log(2.0) / mu + 1e-12


# ---- eqs. (3)-(7) and (22) --------------------------------------------------------------------


def test_free_flight_heads_to_goal_at_nominal_speed(law: Law) -> None:
    out, _ = one(law, (0, 0), (300, 400))
    n = out.direction[0]
    assert n == pytest.approx([0.6, 0.8])
    assert out.speed_mps[0] == pytest.approx(5.0 * math.tanh(500.0))
    # eq. (22) with s_i: u_hat_id = s n - k_3 e|e|^(a-1) - w_av, e = 0 here
    assert out.u_id_mps[0] == pytest.approx(out.speed_mps[0] * n - np.array(law.params.w_av))


def test_observer_correction_enters_u_id(law: Law) -> None:
    e = np.array([0.3, -0.4])
    out, _ = one(law, (0, 0), (100, 0), e=e)
    g = law.params.k_3 * 0.5 ** (law.params.alpha_1 - 1.0)
    expect = out.speed_mps[0] * out.direction[0] - g * e - np.array(law.params.w_av)
    assert out.u_id_mps[0] == pytest.approx(expect)


def test_fig1_cancelling_fields_use_rule7_and_escape(calm_law: Law) -> None:
    """One neighbour straight ahead where sigma = 1/2: F = 0 exactly (Fig. 1's situation)."""
    c = calm_law.c
    d_star = 0.5 * (c.d_r + c.R_c)
    goal = (300.0, 0.0)
    out, _ = one(calm_law, (0, 0), goal, [(d_star, 0.0)], [(0.0, 0.0)])
    assert out.flags[0] & FLAG_DEADLOCK_RULE
    # (-(y - y_g), x - x_g) / |.| = (0, -1): with r - r_g = (-300, 0)
    assert out.direction[0] == pytest.approx([0.0, -1.0])
    assert out.speed_mps[0] > 0.0
    # Closed loop on the estimator kinematics r' = s n (steady state of eq. 33): escapes, stays
    # >= d_s from the static neighbour and reaches the goal.
    r = np.array([0.0, 0.0])
    nearest = math.inf
    for _ in range(20000):
        out, _ = one(calm_law, r, goal, [(d_star, 0.0)], [(0.0, 0.0)])
        r = r + 0.05 * out.speed_mps[0] * out.direction[0]
        nearest = min(nearest, float(np.hypot(*(r - (d_star, 0.0)))))
        if np.hypot(*(r - goal)) < 0.05:
            break
    assert np.hypot(*(r - goal)) < 0.05
    assert nearest >= c.d_s - 1e-6


def test_symmetric_swap_is_not_a_deadlock(calm_law: Law) -> None:
    """Two agents head-on, mirror images: both meet F = 0 together; rule (7) turns both right."""
    a, b = np.array([-150.0, 0.0]), np.array([150.0, 0.0])
    ga, gb = b.copy(), a.copy()
    ua, ub = np.zeros(2), np.zeros(2)
    dmin = math.inf
    deadlock_seen = False
    dt = 0.05
    for _ in range(12000):
        r = np.stack([a, b])
        nb = Neighbours(
            np.stack([b, a]).reshape(2, 1, 2),
            np.stack([ub, ua]).reshape(2, 1, 2),
            np.ones((2, 1), bool),
        )
        out, _ = calm_law(
            r,
            np.zeros((2, 2)),
            np.zeros((2, 2)),
            np.stack([ga, gb]),
            nb,
            dt,
            ControlMemory.initial(2),
        )
        deadlock_seen |= bool(np.any(out.flags & FLAG_DEADLOCK_RULE))
        v = out.speed_mps[:, None] * out.direction
        ua, ub = v[0], v[1]
        a, b = a + dt * ua, b + dt * ub
        dmin = min(dmin, float(np.hypot(*(a - b))))
        if np.hypot(*(a - ga)) < 0.05 and np.hypot(*(b - gb)) < 0.05:
            break
    assert np.hypot(*(a - ga)) < 0.05 and np.hypot(*(b - gb)) < 0.05
    assert dmin >= calm_law.c.d_s - 1e-6
    assert deadlock_seen or dmin > calm_law.c.d_s


# ---- Thm 5 / Thm 7: the safety derivative at d_hat = d_s ----------------------------------------


@settings(max_examples=400, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(
    phi=st.floats(0.0, 2 * math.pi),
    goal_ang=st.floats(0.0, 2 * math.pi),
    goal_dist=st.floats(0.0, 500.0),
    vj=st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0)),
)
def test_safety_derivative_nonnegative_at_ds(
    law: Law, phi: float, goal_ang: float, goal_dist: float, vj: tuple[float, float]
) -> None:
    """At d_hat = d_s, in steady state (u_hat = u_hat_id, e = 0, so r_hat' = s n by eq. 18, 22):
    d/dt d_hat = (s n . r_ji - r_ji . u_js)/d_hat >= 0 wherever the speed is not saturated."""
    c = law.c
    r_i = np.array([0.0, 0.0])
    r_j = -c.d_s * np.array([math.cos(phi), math.sin(phi)])
    goal = goal_dist * np.array([math.cos(goal_ang), math.sin(goal_ang)])
    out, _ = one(law, r_i, goal, [r_j], [vj])
    if out.flags[0] & (FLAG_SPEED_SATURATED | FLAG_DEN_FLOORED):
        return
    r_ji = r_i - r_j
    rate = (out.speed_mps[0] * out.direction[0] @ r_ji - r_ji @ np.asarray(vj)) / c.d_s
    assert rate >= -1e-9


# ---- singular points (docs/spec.md section 7): finite, saturated outputs everywhere --------------------

coord = st.floats(-300.0, 300.0, allow_nan=False)
vel = st.floats(-30.0, 30.0, allow_nan=False)


def _check_bounded(law: Law, out) -> None:
    p = law.params
    for arr in (out.speed_mps, out.direction, out.u_id_mps, out.u_id_dot_mps2, out.accel_mps2):
        assert np.all(np.isfinite(arr))
    assert np.all(np.abs(out.speed_mps) <= p.speed_max + 1e-9)
    assert np.all(np.linalg.norm(out.u_id_mps, axis=1) <= p.velocity_max + 1e-9)
    assert np.all(np.linalg.norm(out.accel_mps2, axis=1) <= p.accel_max + 1e-9)
    assert np.all(np.linalg.norm(out.u_id_dot_mps2, axis=1) <= p.udot_max + 1e-9)


@st.composite
def adversarial(draw):
    """Random geometry plus the adversarial cases: neighbours at exactly d_s and R_c, heading
    perpendicular (den ~ 0), agent at its goal, coincident neighbours."""
    c = LawParams()
    r = np.array([draw(coord), draw(coord)])
    kind = draw(st.sampled_from(["random", "at_goal", "coincident", "at_ds", "at_rc", "den0"]))
    goal = r.copy() if kind == "at_goal" else np.array([draw(coord), draw(coord)])
    k = draw(st.integers(1, 6))
    pos, v = [], []
    for _ in range(k):
        ang = draw(st.floats(0, 2 * math.pi))
        u = np.array([math.cos(ang), math.sin(ang)])
        if kind == "coincident":
            p = r + draw(st.sampled_from([0.0, 1e-9, 1e-7])) * u
        elif kind == "at_ds":
            p = r + c.d_s * u
        elif kind == "at_rc":
            p = r + c.R_c * u
        elif kind == "den0":
            g = goal - r
            g = g / (np.linalg.norm(g) + 1e-300)
            p = r + draw(st.floats(1.0, 100.0)) * np.array([-g[1], g[0]])
        else:
            p = np.array([draw(coord), draw(coord)])
        pos.append(p)
        v.append((draw(vel), draw(vel)))
    u_hat = (draw(vel), draw(vel))
    e = (draw(st.floats(-20, 20)), draw(st.floats(-20, 20)))
    dt = draw(st.sampled_from([1e-6, 0.02, 0.5, 2.0]))
    return r, goal, pos, v, u_hat, e, dt


@settings(max_examples=600, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(case=adversarial())
def test_any_finite_input_gives_finite_saturated_output(law: Law, case) -> None:
    r, goal, pos, v, u_hat, e, dt = case
    out, mem = one(law, r, goal, pos, v, u_hat=u_hat, e=e, dt=dt)
    _check_bounded(law, out)
    out2, _ = one(law, r, goal, pos, v, u_hat=u_hat, e=e, dt=dt, memory=mem)  # derivative path
    _check_bounded(law, out2)


@settings(max_examples=200, suppress_health_check=[HealthCheck.too_slow], deadline=None)
@given(case=adversarial())
def test_cooperative_law_eq24_is_nonnegative_and_bounded(case) -> None:
    law24 = _law24()
    r, goal, pos, v, u_hat, e, dt = case
    out, _ = one(law24, r, goal, pos, v, u_hat=u_hat, e=e, dt=dt)
    _check_bounded(law24, out)
    assert out.speed_mps[0] >= 0.0


_LAW24: list[Law] = []


def _law24() -> Law:
    if not _LAW24:
        lw = make_law(LawParams(speed_law="eq24"))
        warm_up(lw)
        _LAW24.append(lw)
    return _LAW24[0]


def test_coincident_neighbour_flagged(law: Law) -> None:
    out, _ = one(law, (0, 0), (100, 0), [(0, 0)], [(1, 0)])
    assert out.flags[0] & FLAG_COINCIDENT
    assert np.all(np.isfinite(out.accel_mps2))


def test_den_zero_is_floored(law: Law) -> None:
    # Goal north, one neighbour at d = 70 m (sigma < 1/2) placed so that the blended field is
    # exactly perpendicular to r_ji: sigma d = (1 - sigma) d cos(phi), so r_ji . n = 0.
    c = law.c
    d = 70.0
    sig = bump(d, c)
    phi = math.acos(sig / (1.0 - sig))
    p = (d * math.cos(phi), d * math.sin(phi))
    out, _ = one(law, (0, 0), (500, 0), [p], [(-3.0, 0.0)])
    assert out.flags[0] & FLAG_DEN_FLOORED
    _check_bounded(law, out)


def test_neighbour_exactly_at_Rc_is_continuous(law: Law) -> None:
    c = law.c
    base, _ = one(law, (0, 0), (0, 500))
    at, _ = one(law, (0, 0), (0, 500), [(-c.R_c, 0.0)], [(0, 0)])
    beyond, _ = one(law, (0, 0), (0, 500), [(-c.R_c - 1e-9, 0.0)], [(0, 0)])
    assert at.in_range[0] == 1 and beyond.in_range[0] == 0
    assert at.speed_mps[0] == pytest.approx(base.speed_mps[0], abs=1e-6)
    assert at.direction[0] == pytest.approx(base.direction[0], abs=1e-6)


def test_large_obstacle_speed_saturates(law: Law) -> None:
    out, _ = one(law, (0, 0), (200, 0), [(20.0, 1.0)], [(-30.0, 0.0)])
    assert out.flags[0] & FLAG_SPEED_SATURATED
    assert abs(out.speed_mps[0]) == pytest.approx(law.params.speed_max)


def test_large_error_saturates_velocity_and_accel(law: Law) -> None:
    out, _ = one(law, (0, 0), (200, 0), e=(400.0, 0.0), u_hat=(-30.0, 0.0))
    assert out.flags[0] & FLAG_VELOCITY_SATURATED
    assert out.flags[0] & FLAG_ACCEL_SATURATED
    _check_bounded(law, out)


@pytest.mark.parametrize(
    "bad",
    [
        {"r": (math.nan, 0.0)},
        {"goal": (math.inf, 0.0)},
        {"e": (0.0, math.nan)},
        {"u_hat": (math.nan, 1.0)},
    ],
)
def test_nonfinite_self_brakes(law: Law, bad) -> None:
    args = {"r": (0.0, 0.0), "goal": (100.0, 0.0), "e": (0.0, 0.0), "u_hat": (1.0, 0.0)} | bad
    out, mem = one(law, args["r"], args["goal"], e=args["e"], u_hat=args["u_hat"])
    assert out.flags[0] & FLAG_NONFINITE_SELF
    assert "nonfinite_self" in flag_names(int(out.flags[0]))
    assert out.accel_mps2[0] == pytest.approx([0.0, 0.0])
    assert out.u_id_mps[0] == pytest.approx(-np.array(law.params.w_av))  # zero ground velocity
    assert not mem.has_prev[0]


def test_nonfinite_neighbour_brakes_not_dropped(law: Law) -> None:
    out, _ = one(
        law, (0, 0), (100, 0), [(50.0, 0.0), (math.nan, 3.0)], [(0, 0), (0, 0)], u_hat=(4.0, 0.0)
    )
    assert out.flags[0] & FLAG_NONFINITE_NEIGHBOUR
    assert out.u_id_mps[0] == pytest.approx(-np.array(law.params.w_av))
    assert np.all(np.isfinite(out.accel_mps2))
    assert out.accel_mps2[0, 0] < 0.0  # decelerating toward the brake velocity


# ---- eq. (27) and its derivative term ----------------------------------------------------------


def test_accel_law_drives_velocity_error_to_zero_in_finite_time(calm_law: Law) -> None:
    """With e = 0, u_hat' = a (eq. 18b) and a from eq. (27): the error obeys eq. (33)."""
    u = np.array([[3.0, -2.0]])
    mem = ControlMemory.initial(1)
    dt = 0.001
    p = calm_law.params
    q0 = None
    t_hit = None
    for k in range(20000):
        out, mem = calm_law(Z, u, Z, np.array([[500.0, 0.0]]), Neighbours.empty(1), dt, mem)
        q = float(np.linalg.norm(u - out.u_id_mps))
        q0 = q if q0 is None else q0
        if q < 1e-6 and t_hit is None:
            t_hit = k * dt
            break
        u = u + dt * out.accel_mps2
    t_settle = q0 ** (1 - p.beta_2) / (p.lambda_ * (1 - p.beta_2))  # from eq. (34)
    assert t_hit is not None
    assert t_hit == pytest.approx(t_settle, rel=0.15)


def test_u_id_derivative_is_filtered_and_bounded(law: Law) -> None:
    _, mem = one(law, (0, 0), (100, 0))
    # a neighbour pops up (sensed jump): u_hat_id jumps, the derivative stays bounded
    out, _ = one(law, (0, 0), (100, 0), [(35.0, 0.0)], [(-5.0, 0.0)], memory=mem)
    assert np.linalg.norm(out.u_id_dot_mps2[0]) <= law.params.udot_max + 1e-9
    out0, _ = one(law, (0, 0), (100, 0))
    assert out0.u_id_dot_mps2[0] == pytest.approx([0.0, 0.0])  # no history: zero


# ---- one implementation: a fleet call equals N vehicle calls; rotation symmetry ----------------


def test_fleet_call_equals_vehicle_calls(law: Law) -> None:
    rng = np.random.default_rng(3)
    n, k = 7, 5
    r = rng.uniform(-80, 80, (n, 2))
    g = rng.uniform(-300, 300, (n, 2))
    pos = rng.uniform(-120, 120, (n, k, 2))
    v = rng.uniform(-5, 5, (n, k, 2))
    mask = rng.uniform(size=(n, k)) < 0.7
    u = rng.uniform(-3, 3, (n, 2))
    e = rng.uniform(-1, 1, (n, 2))
    fleet, _ = law(r, u, e, g, Neighbours(pos, v, mask), 0.02, ControlMemory.initial(n))
    for i in range(n):
        sel = mask[i]
        single, _ = law(
            r[i : i + 1],
            u[i : i + 1],
            e[i : i + 1],
            g[i : i + 1],
            Neighbours(pos[i : i + 1, sel], v[i : i + 1, sel], np.ones((1, int(sel.sum())), bool)),
            0.02,
            ControlMemory.initial(1),
        )
        assert single.accel_mps2[0] == pytest.approx(fleet.accel_mps2[i], abs=1e-12)
        assert single.u_id_mps[0] == pytest.approx(fleet.u_id_mps[i], abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(theta=st.floats(0, 2 * math.pi), seed=st.integers(0, 10_000))
def test_rotation_equivariance(calm_law: Law, theta: float, seed: int) -> None:
    rng = np.random.default_rng(seed)
    R = rot(theta)
    r = rng.uniform(-50, 50, 2)
    g = rng.uniform(-300, 300, 2)
    pos = rng.uniform(-100, 100, (3, 2))
    v = rng.uniform(-5, 5, (3, 2))
    a, _ = one(calm_law, r, g, pos, v)
    b, _ = one(calm_law, R @ r, R @ g, pos @ R.T, v @ R.T)
    if (a.flags[0] | b.flags[0]) & (FLAG_DEADLOCK_RULE | FLAG_DEN_FLOORED):
        return
    assert b.speed_mps[0] == pytest.approx(a.speed_mps[0], abs=1e-7)
    assert b.accel_mps2[0] == pytest.approx(R @ a.accel_mps2[0], abs=1e-7)


def test_shapes_are_checked(law: Law) -> None:
    with pytest.raises(ValueError, match=r"goal_m must have shape \(1, 2\)"):
        law(Z, Z, Z, np.zeros((2, 2)), Neighbours.empty(1), 0.02, ControlMemory.initial(1))


# ---- the kernel's structure may change, its numbers may not (issue 9) -------------------------


@pytest.mark.parametrize("name", list(law_golden.PARAM_SETS))
def test_law_matches_recorded_golden_outputs(name: str) -> None:
    """Law.__call__ over 4 ticks (memory carried, dt = 0 and NaN included) on the recorded
    random batch and edge cases equals the outputs recorded before the kernel was split."""
    p, inp, want = law_golden.recorded(name)
    law_keys = (*law_golden.OUT_FIELDS, "mem_")
    got = law_golden.evaluate(p, inp)
    for prefix in law_keys:
        law_golden.assert_matches(got, want, prefix)


def test_constants_tuple_never_keys_a_cached_function(law: Law) -> None:
    """Every compiled function taking the constants is inlined into the kernel before typing, so
    the ConstantsTuple type (whose cache key would not see a renamed field) never appears in a
    compiled signature; only the record type (names and offsets in its key) does."""
    import inspect

    from numba.core.registry import CPUDispatcher

    import guidance.law as law_module
    import guidance.observer as observer_module

    taking_c = 0
    for module in (law_module, observer_module):
        for name, f in vars(module).items():
            if not isinstance(f, CPUDispatcher) or f.py_func.__module__ != module.__name__:
                continue
            if "c" in inspect.signature(f.py_func).parameters:
                taking_c += 1
                assert f.targetoptions.get("inline") == "always", name
            for sig in f.signatures:
                assert "ConstantsTuple" not in str(sig), (name, sig)
    assert taking_c >= 15
    # from Python the functions take the record
    assert bump(law.c.d_r - 1.0, law.c) == 1.0


def test_memory_of_another_fleet_size_is_refused(law: Law) -> None:
    z2 = np.zeros((2, 2))
    with pytest.raises(ValueError, match="memory"):
        law(z2, z2, z2, z2 + 100.0, Neighbours.empty(2), 0.02, ControlMemory.initial(1))


# ---- docs/equations.md and docs/decisions.md name real functions and tests ---------------------

_CORE_MODULES = {
    "law", "params", "observer", "neighbours", "constants", "mapping", "sensing", "safety",
}  # fmt: skip


def _resolve(dotted: str) -> object:
    import importlib

    parts = dotted.split(".")
    if parts[0] in _CORE_MODULES:
        parts = ["guidance", *parts]
    for cut in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        for attr in parts[cut:]:
            fields = getattr(obj, "__dataclass_fields__", {})
            obj = fields[attr] if attr in fields else getattr(obj, attr)
        return obj
    raise ImportError(dotted)


@pytest.mark.parametrize("doc", ["equations.md", "decisions.md"])
def test_docs_name_functions_and_tests_that_exist(doc: str) -> None:
    """Every dotted name in the code column resolves (bare names after a law/observer/constants
    name resolve in that module), and every test named in the test column exists."""
    import importlib
    import re
    import types
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    tests_text = "\n".join(p.read_text() for p in (root / "tests").rglob("test_*.py"))
    rows = [r for r in (root / "docs" / doc).read_text().splitlines() if r.startswith("| ")]
    checked = 0
    for row in rows[1:]:
        cells = [c.strip() for c in row.strip("|").split(" | ")]
        if set(cells[0]) <= {"-"}:
            continue
        module = None
        for tok in re.findall(r"`([^`]+)`", cells[-2]):
            if re.fullmatch(r"[A-Za-z_]\w*(\.\w+)+", tok):
                obj = _resolve(tok)
                is_module = isinstance(obj, types.ModuleType)
                # a constant (a dict, a float) has no __module__: the module it is named in
                owner = getattr(obj, "__module__", None) or tok.rsplit(".", 1)[0]
                module = obj if is_module else importlib.import_module(owner)
                checked += 1
            elif re.fullmatch(r"[A-Za-z_]\w*", tok) and module is not None:
                if module.__name__ in ("guidance.law", "guidance.observer", "guidance.constants"):
                    assert hasattr(module, tok), f"{doc}: {tok} not in {module.__name__}"
                    checked += 1
        for tok in re.findall(r"`(test_\w+)`", cells[-1]):
            assert f"def {tok}(" in tests_text or (root / "tests" / f"{tok}.py").exists(), (
                f"{doc}: test {tok} not found"
            )
            checked += 1
    assert checked > 20
