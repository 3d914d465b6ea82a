"""The compiled tick (sim_bridge.tick) against the readable reference loop (sim_bridge.batch,
engine="reference"), and the counter-based sensing generator both draw from (guidance.sensing).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from guidance.sensing import (
    BIAS_TICK,
    STREAM_POS,
    SensingError,
    disc_sample,
    gauss_pair,
    hash_uniform,
)
from sim_bridge.batch import run_scenario
from sim_bridge.scenario import load_scenario

SCEN = Path(__file__).resolve().parents[1] / "config" / "scenarios"
FIELDS = (
    "t_s", "pos_a_m", "pos_b_m", "min_sep_m", "r_hat_m", "u_hat_mps", "u_true_mps",
    "u_id_mps", "accel_mps2", "speed_mps", "wind_goal_dev_mps",
)  # fmt: skip


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("obstacle-2", ["duration_s=25"]),  # class B, uniform sensing, spatial wind
        ("circle-8", ["duration_s=40", "seed=3"]),  # walk sensing: the only stateful model
        ("cross-4", ["duration_s=30", "plant=autopilot", "sensing.model=bias"]),
        ("paper-2", ["duration_s=12", "wind.kind=spatiotemporal"]),  # V swarm, 46 bodies
    ],
)
def test_compiled_tick_equals_reference(name: str, overrides: list[str]) -> None:
    sc, _ = load_scenario(SCEN / f"{name}.yaml", overrides)
    ref = run_scenario(sc, engine="reference", check=False)
    com = run_scenario(sc, engine="compiled", check=False)
    for f in FIELDS:
        a, b = getattr(ref.trajectory, f), getattr(com.trajectory, f)
        assert a.shape == b.shape, f
        np.testing.assert_array_equal(a, b, err_msg=f)  # the same arithmetic: bit for bit
    assert ref.min_sep_aa_m == com.min_sep_aa_m and ref.min_sep_ab_m == com.min_sep_ab_m
    assert ref.sim_time_s == com.sim_time_s and ref.agent_steps == com.agent_steps
    assert ref.guard_ticks == com.guard_ticks
    assert ref.time_to_goal_s == com.time_to_goal_s
    np.testing.assert_array_equal(ref.final_goal_error_m, com.final_goal_error_m)


def test_compiled_stops_where_reference_stops() -> None:
    """The early stop (all within tolerance for hold_s, goals clear) at the same tick."""
    sc, _ = load_scenario(SCEN / "swap-2.yaml", ["duration_s=200"])
    ref = run_scenario(sc, engine="reference", check=False)
    com = run_scenario(sc, engine="compiled", check=False)
    assert ref.sim_time_s == com.sim_time_s < 200.0
    np.testing.assert_array_equal(ref.trajectory.pos_a_m, com.trajectory.pos_a_m)
    # the final state is the stop tick's (the compiled plant pass's step is taken back)
    np.testing.assert_array_equal(ref.final_goal_error_m, com.final_goal_error_m)
    assert ref.min_sep_aa_m == com.min_sep_aa_m


def test_record_every_decimates() -> None:
    sc, _ = load_scenario(SCEN / "cross-4.yaml", ["duration_s=20"])
    full = run_scenario(sc, check=False)
    dec = run_scenario(sc, record_every_s=1.0, check=False)
    assert dec.trajectory.n_t == 21 and full.trajectory.n_t == 201
    np.testing.assert_array_equal(dec.trajectory.pos_a_m, full.trajectory.pos_a_m[::10])
    # the minimum since the previous record covers the skipped ones
    assert dec.trajectory.min_sep_m.min() == full.trajectory.min_sep_m.min()
    with pytest.raises(ValueError, match="record_every_s"):
        run_scenario(sc, record_every_s=0.0, check=False)


def test_hash_generator_is_a_pure_function_of_its_key() -> None:
    u = hash_uniform(7, 0, 3, 1, 2, 0)
    assert u == hash_uniform(7, 0, 3, 1, 2, 0) and 0.0 <= u < 1.0
    others = {hash_uniform(*k) for k in [(8, 0, 3, 1, 2, 0), (7, 1, 3, 1, 2, 0),
              (7, 0, 4, 1, 2, 0), (7, 0, 3, 2, 2, 0), (7, 0, 3, 1, 3, 0), (7, 0, 3, 1, 2, 1)]}  # fmt: skip
    assert u not in others and len(others) == 6
    # draw order and padding do not matter: one pair drawn alone equals it drawn among others
    s1 = SensingError("uniform", 2.0, 1.0, n_observers=3, n_targets=5, seed=4)
    s2 = SensingError("uniform", 2.0, 1.0, n_observers=3, n_targets=5, seed=4)
    a, _ = s1.draw(np.array([2]), np.array([[4]]), tick=9)
    b, _ = s2.draw(np.array([0, 2]), np.array([[1, 3], [0, 4]]), tick=9)
    assert np.array_equal(a[0, 0], b[1, 1])


def test_disc_samples_are_uniform_in_the_disc() -> None:
    r = 3.0
    xy = np.array([disc_sample(1, STREAM_POS, k, 0, 1, r) for k in range(20000)])
    rad = np.hypot(xy[:, 0], xy[:, 1])
    assert rad.max() < r
    assert abs(xy.mean(axis=0)).max() < 0.05 * r  # centred
    assert abs(np.mean(rad**2) - r * r / 2) < 0.03 * r * r  # E r^2 = R^2 / 2 when uniform
    assert abs(np.mean(rad <= r / 2) - 0.25) < 0.02  # area law
    g = np.array([gauss_pair(1, 0, k, 0, 0) for k in range(20000)]).reshape(-1)
    assert abs(g.mean()) < 0.03 and abs(g.std() - 1.0) < 0.03
    # the bias sample is the BIAS_TICK key's, the same at every draw
    s = SensingError("bias", r, r, n_observers=2, n_targets=2, seed=1)
    for k in range(3):
        p, _ = s.draw(np.array([0]), np.array([[1]]), tick=k)
        assert tuple(p[0, 0]) == disc_sample(1, STREAM_POS, BIAS_TICK, 0, 1, r)


def test_masked_slots_draw_nothing() -> None:
    s = SensingError("walk", 1.0, 1.0, n_observers=1, n_targets=3, seed=0, walk_step=0.5)
    before = s.walk_state()[0].copy()
    p, v = s.draw(np.array([0]), np.array([[1, 2]]), mask=np.array([[True, False]]))
    after = s.walk_state()[0]
    assert not np.array_equal(before[0, 1], after[0, 1]) and np.array_equal(
        before[0, 2], after[0, 2]
    )
    assert not p[0, 1].any() and not v[0, 1].any()


def test_bench_suites_merge_into_one_json_object(tmp_path: Path) -> None:
    """fts-bench: each suite's dict merged into one object, written with --json-file too; a
    suite repeating a key is refused (the service's suite adds its keys the same way)."""
    import json

    import tools.bench as tb

    tb.SUITES["a_"] = "tests.test_tick:_suite_a"
    tb.SUITES["b_"] = "tests.test_tick:_suite_b"
    try:
        out = tmp_path / "bench.json"
        assert tb.main(["a_", "--json-file", str(out)]) == 0
        got = json.loads(out.read_text())
        assert got["x_key"] == {"48": 1.0} and "machine" in got
        with pytest.raises(SystemExit, match="repeats keys"):
            tb.main(["a_", "b_"])
    finally:
        del tb.SUITES["a_"], tb.SUITES["b_"]


def _suite_a(quick: bool) -> dict[str, object]:
    return {"x_key": {"48": 1.0}}


def _suite_b(quick: bool) -> dict[str, object]:
    return {"x_key": 2.0}


def test_compiled_grows_its_neighbour_slots() -> None:
    """Ten agents on a ring of 50 m: each senses nine, more than the compiled tick's first
    buffers hold (8 slots), so it grows them mid-run; still the reference's trajectories."""
    from sim_bridge.scenario import AgentSpec, Scenario

    ang = 2 * np.pi * np.arange(10) / 10
    agents = tuple(
        AgentSpec(
            f"a{i}",
            (50.0 * float(np.cos(a)), 50.0 * float(np.sin(a))),
            (400.0 * float(np.cos(a)), 400.0 * float(np.sin(a))),
        )
        for i, a in enumerate(ang)
    )
    sc = Scenario("ring", 8.0, agents)
    ref = run_scenario(sc, engine="reference", check=False)
    com = run_scenario(sc, engine="compiled", check=False)
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(ref.trajectory, f), getattr(com.trajectory, f), f)
    assert ref.min_sep_aa_m == com.min_sep_aa_m < 40.0


@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper-2", ["duration_s=12", "wind.kind=spatiotemporal"]),  # 46 bodies, uniform
        ("obstacle-2", ["duration_s=25"]),  # class B
        ("circle-8", ["duration_s=40", "seed=3"]),  # walk sensing: per-pair state
    ],
)
def test_threads_give_the_same_trajectories(
    name: str, overrides: list[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The compiled tick's agent blocks run in parallel (prange) with threads > 1: each block
    touches only its agents' rows and the minima are reduced exactly after, so 1, 2 and 3
    blocks give the same run bit for bit (here with blocks smaller than run_scenario allows)."""
    from sim_bridge import tick

    monkeypatch.setattr(tick, "MIN_BLOCK_AGENTS", 1)
    sc, _ = load_scenario(SCEN / f"{name}.yaml", overrides)
    one = run_scenario(sc, check=False, threads=1)
    for threads in (2, 3):
        par = run_scenario(sc, check=False, threads=threads)
        for f in FIELDS:
            np.testing.assert_array_equal(
                getattr(one.trajectory, f), getattr(par.trajectory, f), err_msg=f
            )
        assert one.min_sep_aa_m == par.min_sep_aa_m and one.min_sep_ab_m == par.min_sep_ab_m
        assert one.guard_ticks == par.guard_ticks and one.sim_time_s == par.sim_time_s


def test_threads_must_be_a_positive_int() -> None:
    sc, _ = load_scenario(SCEN / "swap-2.yaml", ["duration_s=1"])
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match="threads must be an int >= 1"):
            run_scenario(sc, check=False, threads=bad)  # type: ignore[arg-type]
