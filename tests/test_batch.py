"""Batch simulator: the small scenarios, refereed by ground truth (issue 3)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode
from guidance.law import bump, make_law
from sim_bridge.batch import RunResult, result_metrics, run_scenario, save_run
from sim_bridge.metrics import REQUIRED_KEYS
from sim_bridge.paper_scenarios import scenario_texts
from sim_bridge.scenario import check_assumptions, load_scenario
from sim_bridge.trajectory import Trajectory

ROOT = Path(__file__).resolve().parents[1]
SCEN = ROOT / "config" / "scenarios"

_RUNS: dict[str, RunResult] = {}


def run(name: str) -> RunResult:
    if name not in _RUNS:
        sc, warnings = load_scenario(SCEN / f"{name}.yaml")
        assert warnings == []
        _RUNS[name] = run_scenario(sc)
    return _RUNS[name]


@pytest.mark.parametrize("name", ["swap-2", "cross-4", "circle-8", "obstacle-2"])
def test_small_scenarios_are_safe_and_converge(name: str) -> None:
    res = run(name)
    p = res.scenario.law
    # ground truth: the true minimum separation over every pair with a class-A agent
    assert min(res.min_sep_aa_m, res.min_sep_ab_m) >= p.d_m
    # and, recomputed independently from the recorded true positions
    pa = res.trajectory.pos_a_m
    allpos = np.concatenate([pa, res.trajectory.pos_b_m], axis=1)
    d = np.linalg.norm(pa[:, :, None] - allpos[:, None, :], axis=-1)
    for i in range(pa.shape[1]):
        d[:, i, i] = np.inf
    assert d.min() >= p.d_m
    assert d.min() >= min(res.min_sep_aa_m, res.min_sep_ab_m) - 1e-9  # the tracker sees more
    assert res.reached.all(), res.final_goal_error_m
    assert (res.final_goal_error_m <= p.Delta_e).all()
    m = result_metrics(res)
    assert all(t is not None and t <= res.sim_time_s for t in m["time_to_goal_s"])


def test_obstacle_is_avoided_by_more_than_d_s_minus_errors() -> None:
    res = run("obstacle-2")
    p = res.scenario.law
    # Thm 5: d_hat >= d_s keeps the true distance >= d_m; with small real errors it stays near d_s
    assert res.min_sep_ab_m >= p.d_s - p.eps_s - 2.0


def test_deterministic_for_a_seed() -> None:
    sc, _ = load_scenario(SCEN / "obstacle-2.yaml", ["duration_s=40", "stop_when_reached=false"])
    a = run_scenario(sc)
    b = run_scenario(sc)
    c = run_scenario(sc, seed=99)
    assert np.array_equal(a.trajectory.pos_a_m, b.trajectory.pos_a_m)
    assert not np.array_equal(a.trajectory.pos_a_m, c.trajectory.pos_a_m)


def test_metrics_and_npz_written(tmp_path: Path) -> None:
    res = run("swap-2")
    save_run(res, tmp_path)
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert list(m)[: len(REQUIRED_KEYS)] == list(REQUIRED_KEYS)
    assert m["n_class_a"] == 2 and m["n_class_b"] == 0 and m["min_separation_ab_m"] is None
    z = np.load(tmp_path / "trajectories.npz")
    assert z["pos_a_m"].shape == (len(z["t_s"]), 2, 2)
    assert not list(tmp_path.glob("*.tmp*"))


def test_paper_scenario_files_are_generated() -> None:
    for name, text in scenario_texts().items():
        assert (SCEN / f"{name}.yaml").read_text() == text, (
            f"{name}.yaml is stale: run python -m sim_bridge.paper_scenarios"
        )


def test_paper_scenarios_load_and_report_assumptions() -> None:
    found = {}
    for i in range(1, 6):
        sc, warnings = load_scenario(SCEN / f"paper-{i}.yaml")
        assert warnings == []
        found[i] = [v.assumption for v in check_assumptions(sc)]
    n = {i: len(load_scenario(SCEN / f"paper-{i}.yaml")[0].agents) for i in (1, 4, 5)}
    assert n == {1: 26, 4: 3, 5: 48}
    for i in (3, 4):  # violated on purpose (herding)
        assert "Assumption 5 (obstacle spacing)" in found[i]
    for i in (1, 2, 5):
        assert not any(a.startswith("Assumption 5") for a in found[i])


def test_bad_scenario_is_a_named_error(tmp_path: Path) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(
        "name: x\nduration_s: 10\nagents:\n  - {id: a, start: [0, 0], goal: [1, 1], altitud_m: 3}\n"
    )
    with pytest.raises(
        ConfigError, match=r"bad.yaml:4: agents\[0\].altitud_m.*did you mean 'altitude_m'"
    ):
        load_scenario(p)
    p.write_text("name: x\nduration_s: 10\nagents: []\n")
    with pytest.raises(ConfigError, match="at least one class-A agent"):
        load_scenario(p)
    p.write_text(
        "name: x\nduration_s: 10\nwind: {kind: spatial, amplitude: 1.5}\nagents:\n  - {id: a, start: [0, 0], goal: [1, 1]}\n"
    )
    with pytest.raises(ConfigError, match="exceeds delta_w"):
        load_scenario(p)
    p.write_text(
        "name: x\nduration_s: 10\nplant_rate_hz: 75\nagents:\n  - {id: a, start: [0, 0], goal: [1, 1]}\n"
    )
    with pytest.raises(ConfigError, match="whole multiple"):
        load_scenario(p)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_cli_run_check_and_exit_codes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = _cli(
        "run",
        str(SCEN / "swap-2.yaml"),
        "--out",
        str(out),
        "--no-progress",
        "--no-figures",
        "--no-gif",
        "--record-every",
        "0.5",
        cwd=ROOT,
    )
    assert r.returncode == 0, r.stderr
    assert "2/2 reached" in r.stdout
    assert json.loads((out / "metrics.json").read_text())["reached"] == [True, True]
    assert not list(out.glob("*.png")) and not list(out.glob("*.gif"))
    t_s = Trajectory.load(out).t_s
    assert np.allclose(np.diff(t_s), 0.5)
    r = _cli("run", str(SCEN / "swap-2.yaml"), "--out", str(out), "--record-every", "0", cwd=ROOT)
    assert r.returncode == ExitCode.BAD_INPUT and "--record-every" in r.stderr
    r = _cli("run", str(SCEN / "paper-4.yaml"), "--out", str(tmp_path / "x"), "--strict", cwd=ROOT)
    assert r.returncode == ExitCode.REFUSED == 6 and "Assumption 5" in r.stderr
    assert not (tmp_path / "x").exists()
    r = _cli(
        "run",
        str(SCEN / "swap-2.yaml"),
        "--out",
        str(tmp_path / "y"),
        "--set",
        "law.mu=-1",
        cwd=ROOT,
    )
    assert r.returncode == ExitCode.BAD_INPUT == 2 and "law.mu = -1" in r.stderr
    r = _cli("check", str(SCEN / "paper-3.yaml"), cwd=ROOT)
    assert r.returncode == 0 and "Assumption 5 (obstacle spacing)" in r.stdout


@pytest.mark.parametrize(
    "overrides", [["plant=autopilot"], ["plant=autopilot", "law.w_av=[0, 0]", "law.delta_w=0.3"]]
)
def test_autopilot_plant_same_law(overrides: list[str]) -> None:
    """docs/spec.md section 12: the same law and mapping fly the autopilot plant (velocity tracking, wind rejected
    to a residual); with a real autopilot's w_av ~ 0 too."""
    sc, _ = load_scenario(SCEN / "cross-4.yaml", overrides)
    res = run_scenario(sc)
    assert min(res.min_sep_aa_m, res.min_sep_ab_m) >= sc.law.d_m
    assert res.reached.all()
    assert (res.final_goal_error_m <= sc.law.Delta_e).all()


def _trap_scenario(tmp_path: Path, o2: tuple[float, float]) -> Path:
    """One agent, two static bodies; the e2e test's geometry (tests/system/test_service_e2e.py)."""
    text = f"""
schema_version: 1
name: trap
duration_s: 40
agents: [{{id: v3, start: [4.0, 6.0], goal: [-4.0, 18.0]}}]
obstacles:
  - {{id: o1, motion: constant, start: [0.0, -2.0]}}
  - {{id: o2, motion: constant, start: [{o2[0]}, {o2[1]}]}}
wind: {{kind: constant}}
sensing: {{model: none}}
law: {{d_m: 1.0, eps_s: 0.5, delta_e: 0.5, d_s: 3.0, R_c: 10.0, d_r: 3.5, k_1: 4.0,
      Delta_e: 0.3, speed_max: 8.0, velocity_max: 10.0, accel_max: 6.0, w_av: [0, 0],
      delta_w: 0.3}}
"""
    path = tmp_path / f"trap-{o2[0]}-{o2[1]}.yaml"
    path.write_text(text)
    return path


def test_assumption5_trap_is_a_stable_zero(tmp_path: Path) -> None:
    """D17: a body within R_c + delta_e of a goal (Assumption 5 violated) and a second body in
    range make a stable zero of the blended field (6) behind the first; the agent stalls there
    (rule (7) acts only at the zero itself and the field pushes it back). Safe all the same.
    With the body moved to satisfy Assumption 5, the same agent arrives."""
    sc, _ = load_scenario(_trap_scenario(tmp_path, (1.0, 12.0)))
    assert any(v.assumption == "Assumption 5 (goals clear)" for v in check_assumptions(sc))
    c = make_law(sc.law).c
    goal = np.array([-4.0, 18.0])
    bodies = np.array([[0.0, -2.0], [1.0, 12.0]])

    def field(r: np.ndarray) -> np.ndarray:  # eqs. (3)-(6), re-derived here
        f, prod = np.zeros(2), 1.0
        for b in bodies:
            d = float(np.linalg.norm(r - b))
            s = bump(d, c)
            f, prod = f + s * (r - b) / d, prod * (1.0 - s)
        return f + prod * (goal - r) / np.linalg.norm(goal - r)

    z = np.array([4.0, 6.0])
    for _ in range(30):  # Newton on F(r) = 0
        jac = np.column_stack([(field(z + h) - field(z - h)) / 2e-6 for h in np.eye(2) * 1e-6])
        z = z - np.linalg.solve(jac, field(z))
    assert np.linalg.norm(field(z)) < 1e-9
    assert (np.linalg.eigvals(jac).real < 0).all()  # a stable node: every nearby F points in

    res = run_scenario(sc)
    assert not res.reached[0]
    assert np.linalg.norm(res.trajectory.pos_a_m[-1, 0] - z) < 0.5  # stalled at the zero
    assert res.min_sep_ab_m >= sc.law.d_m

    ok, _ = load_scenario(_trap_scenario(tmp_path, (0.5, 8.0)))
    assert not any(v.assumption.startswith("Assumption 5") for v in check_assumptions(ok))
    assert run_scenario(ok).reached[0]
