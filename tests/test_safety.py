"""The product's safety layer (issue 10): barrier filter (D18), closing deadband (D19), the
product conditions S3-S6 (docs/safety.md), and the minimal failing cases found by the search."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from guidance.law import (
    FLAG_SAFETY_BRAKE,
    FLAG_SAFETY_INFEASIBLE,
    FLAG_SAFETY_PROJECT,
    ControlMemory,
    Neighbours,
    make_law,
)
from guidance.params import LawParams, derive
from guidance.safety import (
    MODE_INFEASIBLE,
    MODE_NONE,
    MODE_PROJECT,
    barrier_offset,
    law_conditions,
    project,
    safety_filter,
    start_distance_min_m,
)
from sim_bridge.batch import run_scenario
from sim_bridge.scenario import check_assumptions, load_scenario
from sim_bridge.search import make_scenario, paper_law

SAFETY_BITS = FLAG_SAFETY_BRAKE | FLAG_SAFETY_PROJECT | FLAG_SAFETY_INFEASIBLE
P = LawParams()
LAW_ON = make_law(P)
LAW_OFF = make_law(replace(P, safety_filter=False))

coord = st.floats(-120.0, 120.0)
vel = st.floats(-12.0, 12.0)


@st.composite
def states(draw: st.DrawFn) -> tuple[np.ndarray, ...]:
    k = draw(st.integers(1, 5))
    r = np.array([[draw(coord), draw(coord)]])
    u = np.array([[draw(vel), draw(vel)]])
    e = np.array([[draw(st.floats(-1, 1)), draw(st.floats(-1, 1))]])
    g = np.array([[draw(st.floats(-500, 500)), draw(st.floats(-500, 500))]])
    pos = r[:, None, :] + np.array([[[draw(coord), draw(coord)] for _ in range(k)]])
    v = np.array([[[draw(vel), draw(vel)] for _ in range(k)]])
    return r, u, e, g, pos, v


def _slacks(
    r: np.ndarray, v: np.ndarray, u_now: np.ndarray, pos: np.ndarray, nv: np.ndarray
) -> np.ndarray:
    """Barrier (S1) slack of rate v for each neighbour, computed here independently."""
    dt = 1.0 / P.control_rate_hz
    d_f = derive(P).D_f
    out = []
    for k in range(pos.shape[0]):
        rel = r - pos[k]
        d = float(np.hypot(*rel))
        if d > P.R_c:
            continue
        p = rel / d if d > 1e-9 else np.array([1.0, 0.0])  # the filter's fixed choice
        closing = -float(p @ (u_now - nv[k]))
        allow = barrier_offset(
            d, closing, d_f, P.brake_fraction * P.accel_max, P.accel_max, P.eps_s, dt
        )
        out.append(float(p @ v) - float(p @ nv[k]) - P.eps_s + allow)
    return np.array(out)


@settings(max_examples=300, deadline=None)
@given(states())
def test_filter_never_acts_when_the_papers_law_is_safe_and_stays_within_limits(
    s: tuple[np.ndarray, ...],
) -> None:
    r, u, e, g, pos, v = s
    nb = Neighbours(pos, v, np.ones(pos.shape[:2], bool))
    mem = ControlMemory.initial(1)
    on, _ = LAW_ON(r, u, e, g, nb, 0.02, mem)
    off, _ = LAW_OFF(r, u, e, g, nb, 0.02, mem)
    # limits: never a setpoint beyond them, never NaN
    assert np.isfinite(on.u_id_mps).all() and np.isfinite(on.accel_mps2).all()
    assert np.hypot(*on.u_id_mps[0]) <= P.velocity_max * (1 + 1e-9)
    assert np.hypot(*on.accel_mps2[0]) <= P.accel_max * (1 + 1e-9)
    # the paper's desired and current rates, and their barrier slacks computed independently
    en = float(np.hypot(*e[0]))
    c0 = np.array(P.w_av) + (P.k_3 * en ** (P.alpha_1 - 1.0) * e[0] if en > 0 else 0.0)
    v_d = off.u_id_mps[0] + c0
    v_c = u[0] + c0
    safe = (_slacks(r[0], v_d, v_c, pos[0], v[0]) >= 1e-9).all() and (
        _slacks(r[0], v_c, v_c, pos[0], v[0]) >= 1e-9
    ).all()
    if safe:
        assert on.flags[0] & SAFETY_BITS == 0
    if on.flags[0] & SAFETY_BITS == 0:
        # not acting means exactly the paper's law
        assert np.array_equal(on.u_id_mps, off.u_id_mps)
        assert np.array_equal(on.accel_mps2, off.accel_mps2)
    if on.flags[0] & FLAG_SAFETY_PROJECT:
        # a projected velocity keeps every barrier
        assert (_slacks(r[0], on.u_id_mps[0] + c0, v_c, pos[0], v[0]) >= -1e-6).all()


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.tuples(st.floats(0, 2 * math.pi), st.floats(-15, 15)), min_size=1, max_size=4),
    st.floats(-15, 15),
    st.floats(-15, 15),
)
def test_projection_is_the_closest_feasible_velocity(
    cons: list[tuple[float, float]], vdx: float, vdy: float
) -> None:
    px = np.array([math.cos(a) for a, _ in cons])
    py = np.array([math.sin(a) for a, _ in cons])
    b = np.array([bb for _, bb in cons])
    cx, cy, vmax = 1.0, -2.0, 12.0
    x, y, ok = project(vdx, vdy, px, py, b, len(cons), cx, cy, vmax)
    g = np.linspace(-vmax, vmax, 241)
    gx, gy = np.meshgrid(g + cx, g + cy)
    inside = np.hypot(gx - cx, gy - cy) <= vmax
    slack = np.min(px[:, None, None] * gx + py[:, None, None] * gy - b[:, None, None], axis=0)
    feas = inside & (slack >= 0)
    assert math.hypot(x - cx, y - cy) <= vmax * (1 + 1e-9)
    if ok:
        assert min(px * x + py * y - b) >= -1e-6
        if feas.any():  # no grid point is closer than the exact optimum (grid step 0.1)
            best = np.min(np.hypot(gx[feas] - vdx, gy[feas] - vdy))
            assert math.hypot(x - vdx, y - vdy) <= best + 1e-6
    else:
        assert not feas.any() or np.max(slack[inside]) < 0.15  # only near-empty sets missed


def test_filter_modes_on_a_head_on_neighbour() -> None:
    """A neighbour 30 m ahead closing at 8 m/s: the desired 5 m/s toward it is projected."""
    d_f = derive(P).D_f
    pos = np.array([[[30.0, 0.0]]])
    nv = np.array([[[-8.0, 0.0]]])
    m = np.ones((1, 1), bool)
    scratch = np.empty((3, 1))
    args = (pos, nv, m, 0, d_f, 6.0, 12.0, 5.0, 20.0, 101.5, 0.02, *scratch)
    x, y, mode = safety_filter(0.0, 0.0, 5.0, 0.0, 5.0, 0.0, 0.0, 0.0, *args)
    assert mode == MODE_PROJECT and x < -4.0 and abs(y) < 1e-9  # backs away along -x
    far = (
        np.array([[[100.0, 0.0]]]),
        np.zeros((1, 1, 2)),
        m,
        0,
        d_f,
        6.0,
        12.0,
        5.0,
        20.0,
        101.5,
        0.02,
        *scratch,
    )
    assert safety_filter(0.0, 0.0, 5.0, 0.0, 5.0, 0.0, 0.0, 0.0, *far)[2] == MODE_NONE
    # boxed in by four neighbours at D_f closing: nothing is feasible, best effort
    ring = np.array([[[d_f, 0.0], [-d_f, 0.0], [0.0, d_f], [0.0, -d_f]]])
    rv = -ring / d_f * 12.0
    box = (
        ring,
        rv,
        np.ones((1, 4), bool),
        0,
        d_f,
        6.0,
        12.0,
        5.0,
        20.0,
        101.5,
        0.02,
        *np.empty((3, 4)),
    )
    assert safety_filter(0.0, 0.0, 5.0, 0.0, 0.0, 0.0, 0.0, 0.0, *box)[2] == MODE_INFEASIBLE


def test_bias_standstill_is_removed_by_the_closing_deadband() -> None:
    """Minimal case of the issue's non-arrivals: a neighbour resting at its goal 60 m ahead,
    sensed moving toward the agent at 4 m/s (a velocity bias within eps_s = 5 m/s). Eq. (41)
    gives a negative v_j and eq. (40) a speed <= 0 short of it: the agent stands still for good.
    D19 ignores closing speeds within the sensing bound outside d_s."""
    r = np.zeros((1, 2))
    g = np.array([[400.0, 0.0]])
    pos = np.array([[[60.0, 40.0]]])  # ahead, off the straight line
    rel = r[0] - pos[0, 0]
    v = np.array([[rel / np.hypot(*rel) * 4.0]])  # sensed: closing at 4 m/s
    nb = Neighbours(pos, v, np.ones((1, 1), bool))
    z = np.zeros((1, 2))
    paper = make_law(replace(P, closing_deadband_mps=0.0, safety_filter=False))
    out_paper, _ = paper(r, z, z, g, nb, 0.02, ControlMemory.initial(1))
    out, _ = LAW_ON(r, z, z, g, nb, 0.02, ControlMemory.initial(1))
    assert out_paper.speed_mps[0] <= 0.0
    assert out.speed_mps[0] > 1.0


def test_dense_lattice_collides_with_the_papers_law_and_not_with_the_filter() -> None:
    """Shrunk from the issue's family: lattice seed 3 (14 agents 30.4-32 m apart on a triangular
    lattice, d_s = 29, goals 2 R_c apart, constant-bias sensing, mild spatial wind)."""
    sc = make_scenario("lattice", 3)
    assert len(sc.agents) == 14
    paper = run_scenario(replace(sc, law=paper_law(sc.law)))
    safe = run_scenario(sc)
    assert min(paper.min_sep_aa_m, paper.min_sep_ab_m) < P.d_m
    assert min(safe.min_sep_aa_m, safe.min_sep_ab_m) >= P.d_m
    # and the extended check says why it cannot guarantee this layout
    names = [v.assumption for v in check_assumptions(sc)]
    assert names == ["Product S3 (start distance)"]


def test_product_conditions_name_the_failing_condition_and_by_how_much() -> None:
    assert law_conditions(P) == []
    assert start_distance_min_m(P) == pytest.approx(41.18, abs=0.01)
    names = [n for n, _ in law_conditions(P, obstacle_speed_mps=9.0)]
    assert names == ["S4 (class-B speed)"]
    ((name, detail),) = law_conditions(P, obstacle_accel_mps2=math.inf)
    assert name.startswith("S5") and "corner" in detail
    ((name, detail),) = law_conditions(replace(P, safety_filter=False))
    assert name.startswith("S6")
    ((name, detail),) = law_conditions(replace(P, d_s=25.0))
    assert name.startswith("S1") and "short by 3.936 m" in detail, detail
    v = [x for x in check_assumptions(make_scenario("inside", 0)) if "S3" in x.assumption]
    assert v and "short by" in v[0].detail


@pytest.mark.parametrize("name", ["paper-1", "paper-2", "paper-5"])
def test_paper_scenarios_keep_the_product_conditions(name: str) -> None:
    from pathlib import Path

    sc, _ = load_scenario(
        Path(__file__).resolve().parents[1] / "config" / "scenarios" / f"{name}.yaml"
    )
    assert not [v for v in check_assumptions(sc) if v.assumption.startswith("Product")]


def test_two_binding_neighbours_break_the_papers_one_dimensional_speed() -> None:
    """Thms 5/7 bound d_hat' at d_s for one neighbour. With two inside d_s, one behind the
    heading (a lower bound on s) and one ahead (an upper bound), the soft-min (even a hard min,
    mu = 1e4, no saturation) takes the smaller and d_hat to the one behind decreases."""
    p = replace(P, mu=1e4, speed_max=1e6, velocity_max=1e6, safety_filter=False)
    law = make_law(p)
    r = np.zeros((1, 2))
    g = np.array([[0.0, 500.0]])
    pos = np.array([[[-20.0, -15.0], [22.0, -15.0]]])  # both inside d_s = 29
    v = np.array([[[3.0, 2.0], [-1.0, 0.0]]])  # the first closes on i
    nb = Neighbours(pos, v, np.ones((1, 2), bool))
    z = np.zeros((1, 2))
    out, _ = law(r, z, z, g, nb, 0.02, ControlMemory.initial(1))
    rji = r[0] - pos[0]
    ddot = (
        out.speed_mps[0] * rji @ out.direction[0] - np.einsum("kd,kd->k", rji, v[0])
    ) / np.hypot(*rji.T)
    assert ddot.min() < -0.5  # the paper's law lets one of them close in
    on, _ = LAW_ON(r, z, z, g, nb, 0.02, ControlMemory.initial(1))
    assert on.flags[0] & SAFETY_BITS  # the barrier sees it and acts


@pytest.mark.slow
def test_an_accepted_random_scenario_is_safe_and_arrives() -> None:
    """One scenario of the randomized search (python -m sim_bridge.search --family random
    --accepted-only: the bench command for >= 1,000) that the extended check accepts: 6 agents,
    3 class-B bodies, spatio-temporal wind."""
    sc = make_scenario("random", 2)
    assert check_assumptions(sc) == []
    res = run_scenario(sc)
    assert min(res.min_sep_aa_m, res.min_sep_ab_m) >= sc.law.d_m
    assert res.reached.all()


def test_a_start_inside_d_s_is_flagged_and_separated() -> None:
    """Outside the conditions (a pair 11 m apart, d_s = 29): the check says the guarantee does
    not apply, and the law never lets the pair come closer than it started."""
    sc = make_scenario("inside", 1)
    names = [v.assumption for v in check_assumptions(sc)]
    assert "Assumption 3 (starts)" in names and "Product S3 (start distance)" in names
    d0 = float(np.hypot(*(sc.starts()[0] - sc.starts()[1])))
    short = replace(sc, duration_s=60.0, agents=sc.agents[:6])
    res = run_scenario(short)
    assert min(res.min_sep_aa_m, res.min_sep_ab_m) >= d0 - 0.5
    assert res.guard_ticks["safety_project"] + res.guard_ticks["safety_infeasible"] > 0


def test_the_config_check_warns_when_the_filter_is_off() -> None:
    from guidance.params import validate

    assert validate(P) == []
    (w,) = validate(replace(P, safety_filter=False))
    assert "law.safety_filter" in w and "S6" in w


def _passing_a_resting_agent(
    seed: int, band_mps: float, liveness: bool = True
) -> tuple[int, float]:
    from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec, WindSpec

    sc = Scenario(
        name="standstill",
        duration_s=320.0,
        seed=seed,
        agents=(
            AgentSpec("a", (0.0, 0.0), (0.0, 0.0)),  # resting at its goal
            AgentSpec("b", (-250.0, 50.0), (250.0, 50.0), 32.0),  # passes it 50 m off
        ),
        law=replace(P, closing_deadband_mps=band_mps, liveness=liveness),
        sensing=SensingSpec(model="bias"),
        wind=WindSpec(kind="constant"),
        record_rate_hz=1.0,
    )
    assert check_assumptions(sc) == []
    r = run_scenario(sc)
    return int(r.reached.sum()), float(r.final_goal_error_m.max())


def test_bias_standstill_scenario_arrives_with_the_deadband() -> None:
    """Scenario-level C2: agent b passes agent a resting at its goal; constant-bias sensing. With
    eq. (41) as printed, b stops about 300 m short for good in 4 of seeds 0-9 (0, 1, 3, 9 with
    the counter-based sensing generator of issue 14; seed 0 here); with D19 all 10 arrive.
    Liveness (D21) off for the first: with it on, the standstill is detected and escaped even
    without D19."""
    reached, err = _passing_a_resting_agent(0, 0.0, liveness=False)
    assert reached == 1 and err > 250.0
    reached, err = _passing_a_resting_agent(0, 0.0, liveness=True)
    assert reached == 2 and err < P.Delta_e
    reached, err = _passing_a_resting_agent(0, P.closing_deadband_mps)
    assert reached == 2 and err < P.Delta_e


def test_bias_chatter_beside_a_resting_neighbour_arrives() -> None:
    """Random seed 553 (15 agents, 4 class-B bodies, bias sensing, accepted by the check): with
    the deadband on closing neighbours ahead only, one agent chattered 234 m short beside a
    resting neighbour (eq. 41's eps_i J / den -> -inf for a receding bias at den -> 0+); the
    D19 band on receding neighbours too lets every agent arrive."""
    sc = make_scenario("random", 553)
    assert check_assumptions(sc) == []
    res = run_scenario(sc)
    assert res.reached.all(), res.final_goal_error_m
    assert min(res.min_sep_aa_m, res.min_sep_ab_m) >= sc.law.d_m


def test_a_head_on_pair_inside_d_s_separates_at_full_acceleration() -> None:
    """Outside the conditions (deliverable 5): two agents 10 m apart at rest, each goal beyond
    the other (the worst case: the paper's field pulls them through each other). The run says
    the guarantee does not apply (Assumption 3, S3 with the numbers); the filter pushes them
    apart at accel_max (saturated, mostly along the line of centres) from the first tick, the
    distance never shrinks, the pair separates at the barrier's rate and D_f is regained within
    4 s (2.9 s measured)."""
    from sim_bridge.batch import result_metrics
    from sim_bridge.scenario import AgentSpec, Scenario, SensingSpec, WindSpec

    sc = Scenario(
        name="inside-head-on",
        duration_s=10.0,
        seed=0,
        agents=(
            AgentSpec("a", (0.0, 0.0), (600.0, 0.0)),
            AgentSpec("b", (10.0, 0.0), (-600.0, 0.0), 32.0),
        ),
        law=P,
        sensing=SensingSpec(model="none"),
        wind=WindSpec(kind="constant"),
        record_rate_hz=50.0,
    )
    res = run_scenario(sc)
    m = result_metrics(res)
    assert m["guarantee"].startswith("does not apply: Assumption 3 (starts): a and b start 10.0 m")
    assert "Product S3 (start distance)" in m["guarantee"] and "short by 31.18 m" in m["guarantee"]
    tr = res.trajectory
    rel = tr.pos_a_m[:, 0] - tr.pos_a_m[:, 1]
    d = np.hypot(*rel.T)
    assert (np.diff(d) >= -1e-9).all() and res.min_sep_aa_m >= 10.0 - 1e-9
    early = tr.t_s < 0.1
    assert tr.accel_mps2 is not None
    acc = tr.accel_mps2[early, 0]
    assert np.allclose(np.hypot(*acc.T), P.accel_max)  # saturated: as fast as the limit allows
    assert ((acc * rel[early] / d[early, None]).sum(-1) > 0.8 * P.accel_max).all()  # a flees b
    # then apart at the barrier's separating rate (>= eps_s = 5 m/s between the two) until D_f
    rate = np.diff(d) / np.diff(tr.t_s)
    mid = (tr.t_s[1:] > 1.0) & (d[1:] < derive(P).D_f)
    assert mid.any() and (rate[mid] >= P.eps_s - 0.1).all()
    assert tr.t_s[np.argmax(d >= derive(P).D_f)] < 4.0 and d.max() >= derive(P).D_f
    assert res.guard_ticks["safety_project"] + res.guard_ticks["safety_infeasible"] > 0
