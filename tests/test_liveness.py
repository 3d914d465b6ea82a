"""Liveness beyond the paper (issue 10 item 4, D21): no-progress detection, the escape by a
rotated goal, its reporting (metrics.json, the service's status), and that it leaves the
safety layer and the paper's law alone."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from guidance.law import ControlMemory, Neighbours, make_law
from guidance.liveness import (
    BLOCKED,
    ESCAPES,
    STALL_TIME_S,
    STALLED,
    Liveness,
    initial_state,
    liveness_step,
)
from guidance.params import LawParams
from guidance.service import api
from guidance.service.config import load_service_config
from guidance.service.controller import Controller
from guidance.service.link import PositionSample
from sim_bridge.batch import result_metrics, run_scenario
from sim_bridge.scenario import (
    AgentSpec,
    Scenario,
    SensingSpec,
    WindSpec,
    check_assumptions,
    load_scenario,
)
from tests.test_batch import _trap_scenario

P = LawParams()
LAW = make_law(P)
DT = 0.02
NONE3 = np.zeros((1, 0, 2))
NONE_MASK = np.zeros((1, 0), bool)


def _hold(live: Liveness, r: np.ndarray, g: np.ndarray, seconds: float, t0: float = 0.0) -> float:
    """Call the detector every tick for ``seconds`` with the agent held at ``r``."""
    t = t0
    for _ in range(round(seconds / DT)):
        live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT)
        t += DT
    return t


def _never_stalled(
    live: Liveness, r: np.ndarray, g: np.ndarray, pos: np.ndarray, vel: np.ndarray, blocked: float
) -> None:
    """Three windows beside one sensed neighbour: the goal is given as is at every tick, never
    a stall or an escape, and the neighbour is seen as ``blocked`` (1: resting at the goal,
    2: traffic in range)."""
    mask = np.ones((1, 1), bool)
    t = 0.0
    for _ in range(round(3 * P.liveness_window_s / DT)):
        o = live.goal(r, g, pos, vel, mask, t, DT)
        t += DT
        assert np.array_equal(o, g)
    assert not live.stalled[0] and live.state[0, BLOCKED] == blocked and live.escapes[0] == 0


def test_a_held_agent_is_stalled_after_the_window_and_escapes_by_a_rotated_goal() -> None:
    live = Liveness(LAW, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[800.0, 0.0]])
    t = _hold(live, r, g, P.liveness_window_s - 1.0)
    assert not live.stalled[0]
    t = _hold(live, r, g, 1.0 + 3 * DT, t)
    assert live.stalled[0] and live.escapes[0] == 1
    o = live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT)
    # same distance to the (sub-)goal, direction rotated by liveness_escape_rad
    assert np.hypot(*(o - r)[0]) == pytest.approx(800.0)
    ang = math.atan2(o[0, 1] - r[0, 1], o[0, 0] - r[0, 0])
    assert abs(ang) == pytest.approx(P.liveness_escape_rad)
    # after the escape the true goal comes back; a new best clears the stall
    t = _hold(live, r, g, P.liveness_escape_s + 3 * DT, t)
    assert np.array_equal(live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT), g)
    stall = live.stall_time_s[0]
    assert stall == pytest.approx(P.liveness_escape_s, abs=10 * DT)
    closer = r + np.array([[P.liveness_progress_m + 1.0, 0.0]])
    live.goal(closer, g, NONE3, NONE3, NONE_MASK, t + DT, DT)
    assert not live.stalled[0] and live.stall_time_s[0] == pytest.approx(stall, abs=2 * DT)


def test_a_second_escape_takes_the_other_side_and_lasts_longer() -> None:
    live = Liveness(LAW, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[0.0, 900.0]])
    t = _hold(live, r, g, P.liveness_window_s + 3 * DT)
    first = live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT)
    t = _hold(live, r, g, P.liveness_escape_s + P.liveness_window_s + 3 * DT, t)
    assert live.escapes[0] == 2
    second = live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT)
    assert np.sign(first[0, 0]) == -np.sign(second[0, 0])  # mirrored about the goal line
    t = _hold(live, r, g, 1.5 * P.liveness_escape_s, t)  # still escaping (2 x the first)
    assert not np.array_equal(live.goal(r, g, NONE3, NONE3, NONE_MASK, t, DT), g)


def test_escape_turns_away_from_the_neighbours() -> None:
    live = Liveness(LAW, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[800.0, 0.0]])
    pos = np.array([[[30.0, 40.0]]])  # a neighbour ahead-left (east > 0), resting (a bias)
    vel = np.array([[[3.0, 0.0]]])
    mask = np.ones((1, 1), bool)
    t = 0.0
    o = g
    for _ in range(round((P.liveness_window_s + 1.0) / DT)):
        o = live.goal(r, g, pos, vel, mask, t, DT)
        t += DT
    assert live.stalled[0] and o[0, 1] < 0.0  # the escape turns east-negative, away from it


def test_traffic_in_range_is_not_a_stall() -> None:
    """A neighbour in range moving faster than liveness_rest_mps: the paper's law is resolving
    a live encounter (or a body herds the agent): no stall is counted, no escape (random seed
    269: an escape while a class-B body herded the agent left it 56 m short)."""
    live = Liveness(LAW, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[800.0, 0.0]])
    pos = np.array([[[50.0, 30.0]]])
    vel = np.array([[[0.0, P.liveness_rest_mps + 0.5]]])
    _never_stalled(live, r, g, pos, vel, blocked=2.0)


@pytest.mark.slow
def test_herded_agent_is_not_sent_away_by_an_escape() -> None:
    """Random seed 269 (15 agents, a class-B body, accepted by the check): with a first version
    that counted stalls in traffic, agent a7, pushed 450 -> 870 m from its goal by the body,
    was sent on escapes of growing length and ended 56 m short; now every agent arrives (at
    320 s, as with liveness off)."""
    from sim_bridge.search import make_scenario

    sc = make_scenario("random", 269)
    assert check_assumptions(sc) == []
    res = run_scenario(sc)
    assert res.reached.all() and min(res.min_sep_aa_m, res.min_sep_ab_m) >= sc.law.d_m


def test_a_resting_neighbour_at_the_goal_blocks_and_is_not_a_stall() -> None:
    live = Liveness(LAW, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[300.0, 0.0]])
    pos = np.array([[[300.0 - 20.0, 5.0]]])  # resting 20.6 m from the goal
    vel = np.array([[[1.0, -2.0]]])  # sensed with a bias, slower than liveness_rest_mps
    _never_stalled(live, r, g, pos, vel, blocked=1.0)


def test_off_near_the_goal_nonfinite_and_new_goal_give_the_goal_as_is() -> None:
    off = make_law(replace(P, liveness=False))
    live = Liveness(off, 1)
    r, g = np.array([[0.0, 0.0]]), np.array([[800.0, 0.0]])
    _hold(live, r, g, 3 * P.liveness_window_s)
    assert not live.stalled[0] and live.escapes[0] == 0
    near = Liveness(LAW, 1)
    _hold(near, g - np.array([[P.liveness_progress_m / 2, 0.0]]), g, 3 * P.liveness_window_s)
    assert not near.stalled[0]
    nan = Liveness(LAW, 1)
    o = nan.goal(np.array([[math.nan, 0.0]]), g, NONE3, NONE3, NONE_MASK, 0.0, DT)
    assert np.array_equal(o, g)  # the law's D8 brake handles it; NaN never made here
    bad = Liveness(LAW, 1)  # a non-finite neighbour slot is skipped, not propagated
    o = bad.goal(r, g, np.full((1, 1, 2), math.nan), np.zeros((1, 1, 2)), np.ones((1, 1), bool),
                 0.0, DT)  # fmt: skip
    assert np.array_equal(o, g)
    # a new goal starts a new episode: the window restarts
    t = _hold(live := Liveness(LAW, 1), r, g, P.liveness_window_s - 1.0)
    g2 = np.array([[0.0, 800.0]])
    _hold(live, r, g2, 2.0, t)
    assert not live.stalled[0]


@njit(cache=True)
def _compiled_caller(carr, r, g, pos, vel, mask, state, o_goal, ticks):  # type: ignore[no-untyped-def]
    for k in range(ticks):
        liveness_step(carr, r, g, pos, vel, mask, k * 0.02, 0.02, state, o_goal)


def test_callable_from_a_compiled_loop() -> None:
    """The interface the fleet kernel uses: arrays only, from inside another @njit loop."""
    n = 3
    state = initial_state(n)
    o_goal = np.zeros((n, 2))
    r = np.zeros((n, 2))
    g = np.array([[500.0, 0.0], [0.0, 500.0], [2.0, 0.0]])  # the third within progress_m
    pos, vel, mask = np.zeros((n, 0, 2)), np.zeros((n, 0, 2)), np.zeros((n, 0), np.bool_)
    ticks = round((P.liveness_window_s + 1.0) / 0.02)
    _compiled_caller(LAW.c_array, r, g, pos, vel, mask, state, o_goal, ticks)
    assert list(state[:, STALLED]) == [1.0, 1.0, 0.0] and list(state[:, ESCAPES]) == [1, 1, 0]
    assert state[0, STALL_TIME_S] > 0.0 and np.array_equal(o_goal[2], g[2])


def _trap(tmp_path: Path, liveness: bool) -> Scenario:
    sc, _ = load_scenario(_trap_scenario(tmp_path, (1.0, 12.0)))
    law = replace(
        sc.law,
        liveness=liveness,
        liveness_window_s=5.0,  # the trap is 10 x smaller than the defaults' world (R_c = 10 m)
        liveness_progress_m=1.0,
        liveness_escape_s=3.0,
        liveness_block_m=3.0,
        liveness_rest_mps=0.6,
    )
    return replace(sc, duration_s=120.0, law=law)


def test_the_stable_zero_of_d17_is_escaped_safely(tmp_path: Path) -> None:
    """D17's trap (a stable node of the blended field; Assumption 5 broken): with liveness off
    the agent sits at the zero for good, 14.5 m short; with it on it is stalled once, escapes by
    the rotated goal and arrives, no closer to the bodies than before (safety is still the
    speed law's and the filter's)."""
    sc_off, sc_on = _trap(tmp_path, False), _trap(tmp_path, True)
    off = run_scenario(sc_off)
    assert not off.reached[0] and off.final_goal_error_m[0] > 10.0
    on = run_scenario(sc_on)
    assert on.reached[0] and 0.0 < on.stall_time_s[0] < 20.0 and not on.stalled[0]
    assert on.min_sep_ab_m >= sc_on.law.d_m and on.min_sep_ab_m >= off.min_sep_ab_m - 0.01
    m = json.loads(json.dumps(result_metrics(on), allow_nan=False))
    assert m["stalled"] == [False] and m["stalled_count"] == 0 and m["stall_time_s"][0] > 0.0
    assert m["guarantee"].startswith("does not apply: Assumption 5")


def test_no_stall_no_change() -> None:
    """Where nothing stalls the run is the same with liveness on and off, bit for bit."""
    sc = Scenario(
        name="free",
        duration_s=120.0,
        seed=1,
        agents=(AgentSpec("a", (0.0, 0.0), (400.0, 100.0)),),
        sensing=SensingSpec(model="uniform"),
        wind=WindSpec(kind="spatial"),
        record_rate_hz=5.0,
    )
    on = run_scenario(sc)
    off = run_scenario(replace(sc, law=replace(sc.law, liveness=False)))
    assert on.reached[0] and on.stall_time_s[0] == 0.0
    assert np.array_equal(on.trajectory.pos_a_m, off.trajectory.pos_a_m)
    m = result_metrics(on)
    assert m["guarantee"] == "applies" and check_assumptions(sc) == []


# --- the service ------------------------------------------------------------------------------


def test_service_status_reports_stall_and_guarantee() -> None:
    """The controller runs the same detector on its tick; the status carries stalled,
    stall_time_s and the guarantee. The vehicle follows its velocity setpoint except that it
    cannot pass north = 100 m (a wall the law does not know of): stalled after the window."""
    law = make_law(LawParams(w_av=(0.0, 0.0), delta_w=0.5))
    c = Controller(law, (400.0, 0.0), (0.0, 0.0, 0.0), -20.0)

    def none(r: tuple[float, float]) -> tuple[Neighbours, bool]:
        return Neighbours.empty(1), False

    last = None
    n, e = 0.0, 0.0
    for k in range(round((2 * law.params.liveness_window_s + 60.0) / DT)):
        last = c.tick(PositionSample(1000 + 20 * k, n, e, -20.0), none, active=True)
        assert last is not None
        n = min(n + DT * last.vel_sp_mps[0], 100.0)
        e = e + DT * last.vel_sp_mps[1]
    assert last is not None and last.stalled and last.stall_time_s > 1.0
    assert last.guarantee == "applies"
    doc = api.status_document(
        vehicle_id="v0", state="engaged", autopilot="px4", version=None, mode=None,
        armed=True, active=True, streaming=True, last=last, snapshot=None,
        goal_m=(400.0, 0.0), heartbeat_age_s=0.0, position_age_s=0.0, neighbour_ages_s={},
        flags=[], latency_us=[], counters={},
    )  # fmt: skip
    doc = json.loads(json.dumps(doc, allow_nan=False))
    assert doc["stalled"] is True and doc["stall_time_s"] > 1.0 and doc["guarantee"] == "applies"
    # inactive: no stall is counted, the total is kept
    r = c.tick(PositionSample(1000 + 20 * 10_000, 0.0, 0.0, -20.0), none, active=False)
    assert r is not None and not r.stalled


def test_service_status_says_the_guarantee_does_not_apply_for_a_start_inside() -> None:
    law = make_law(LawParams(w_av=(0.0, 0.0), delta_w=0.5))
    c = Controller(law, (400.0, 0.0), (0.0, 0.0, 0.0), -20.0)
    near = Neighbours(np.array([[[12.0, 0.0]]]), np.zeros((1, 1, 2)), np.ones((1, 1), bool))

    def close(r: tuple[float, float]) -> tuple[Neighbours, bool]:
        return near, False

    r = None
    for k in range(5):
        r = c.tick(PositionSample(1000 + 20 * k, 0.0, 0.0, -20.0), close, active=True)
    assert r is not None and r.guarantee.startswith("does not apply: S3 (start distance)")
    assert "12.00 m" in r.guarantee
    # the law separates: the commanded acceleration points away from the neighbour, saturated
    assert r.acc_sp_mps2[0] < -0.9 * law.params.accel_max


def test_service_config_check_names_s4() -> None:
    example = Path(__file__).resolve().parents[1] / "config" / "fleet-example.yaml"
    _, w = load_service_config(example, ["records.dir=''"])
    (s4,) = [x for x in w if "S4" in x]
    assert "neighbours.max_speed_mps = 20" in s4 and "flee speed" in s4
    _, w = load_service_config(example, ["records.dir=''", "neighbours.max_speed_mps=8"])
    assert not any("S4" in x for x in w)


def test_the_papers_law_is_not_touched() -> None:
    """The law itself takes the goal it is given (the golden outputs call it directly): with
    the same goal, liveness on or off, the law's output is identical."""
    r = np.array([[0.0, 0.0]])
    z = np.zeros((1, 2))
    g = np.array([[300.0, 40.0]])
    nb = Neighbours(np.array([[[60.0, 10.0]]]), np.array([[[-3.0, 0.0]]]), np.ones((1, 1), bool))
    a, _ = LAW(r, z, z, g, nb, DT, ControlMemory.initial(1))
    b, _ = make_law(replace(P, liveness=False))(r, z, z, g, nb, DT, ControlMemory.initial(1))
    assert np.array_equal(a.accel_mps2, b.accel_mps2) and np.array_equal(a.u_id_mps, b.u_id_mps)
