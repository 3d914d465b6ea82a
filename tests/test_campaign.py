"""fts-campaign (issue 15): specs, generation, the bound, and real campaigns in real processes.

The campaigns here are small (2-3 agents, short trips) so 50 scenarios take well under a minute;
they run ``python -m sim_bridge.campaign.cli`` as a subprocess, on the local process pool and on a
real Dask cluster (``dask scheduler`` + two ``dask worker`` processes on 127.0.0.1, free ports),
killed with SIGKILL mid-run and resumed, and a failing scenario is replayed by ``fts-scenario
run`` (``python -m sim_bridge.cli``) from its saved YAML.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sqlite3
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from guidance.errors import ConfigError
from guidance.ports import free_port
from sim_bridge.campaign.generate import generate, scenario_yaml
from sim_bridge.campaign.report import _log_binom_cdf, clopper_pearson_upper, rate_text
from sim_bridge.campaign.spec import load_campaign
from sim_bridge.campaign.store import Store, deterministic, flatten_metrics
from sim_bridge.scenario import load_scenario
from tests.helpers import wait_for

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "config" / "campaigns").glob("*.yaml"))
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}

# Tiny scenarios; one family with an impossible reach tolerance (Delta_e is only the referee's
# tolerance, the law does not read it) so that some scenarios fail and are saved as YAML.
TINY = """\
schema_version: 1
name: tiny
seed: 7
scenarios: 50
families:
  - name: pair
    weight: 4
    class_a: {min: 2, max: 3}
    layouts: [random, circle, crossing, grid]
    travel_m: {min: 20, max: 60}
    start_margin_m: {min: 1, max: 5}
    class_b: {count: {min: 0, max: 1}, motions: [straight, circling]}
    law: {mu: {min: 20, max: 60}}
  - name: strict-tolerance
    weight: 1
    class_a: 2
    layouts: [random]
    travel_m: {min: 20, max: 60}
    law: {Delta_e: 1.0e-9}
"""


def _spec(tmp: Path, text: str = TINY, name: str = "tiny.yaml") -> Path:
    p = tmp / name
    p.write_text(text)
    return p


def _campaign(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sim_bridge.campaign.cli", *args],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def _rows(out: Path) -> list[dict[str, object]]:
    with Store(out / "results.sqlite") as st:
        return st.rows()


# ---------------------------------------------------------------------------------------------
# specs
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_specs_load(path: Path) -> None:
    c = load_campaign(path)
    assert c.spec.families and len(c.spec_hash) == 16
    g = generate(c, 0)
    assert g.scenario.duration_s > 0 and g.seed >= 0


def test_shipped_specs_are_the_three_the_issue_names() -> None:
    # the three issue 15 names, and issue 10's search as a campaign (guarantee.yaml)
    names = {"nominal.yaml", "adversarial.yaml", "paper-sweep.yaml", "guarantee.yaml"}
    assert {p.name for p in SHIPPED} == names


@pytest.mark.parametrize(
    "edit,key,rule,line",
    [
        (
            ("travel_m:", "travl_m:"),
            "families[0].travl_m",
            "unknown key (did you mean 'travel_m'?)",
            10,
        ),
        (("max: 3}", "max: 300}"), "families[0].class_a", "must lie in [1, 200]", 8),
        (("weight: 4", "weight: -1"), "families[0].weight", "must be > 0", 7),
        (("Delta_e: 1.0e-9", "warp: 2"), "families[1].law.warp", "unknown or non-numeric law", 19),
        (("seed: 7", "seed: 7\nseed: 8"), "seed", "is written twice", 4),
        (("name: tiny", "name: &n tiny"), "config", "YAML anchor &n is refused", 2),
        (
            ("layouts: [random]", "layouts: [random]\n    breaks: goals"),
            "families[1].accept",
            "must be 'any' in an adversarial family",
            None,
        ),
        (
            ("law: {mu: {min: 20, max: 60}}", "law: {mu: 20}\n    sensing: {bound_fraction: 1.5}"),
            "families[0].sensing.bound_fraction",
            "must lie in [0, 1]",
            14,
        ),
    ],
)
def test_bad_specs_are_refused_with_key_rule_and_line(
    tmp_path: Path, edit: tuple[str, str], key: str, rule: str, line: int | None
) -> None:
    text = TINY.replace(*edit, 1)
    assert text != TINY
    with pytest.raises(ConfigError) as ei:
        load_campaign(_spec(tmp_path, text))
    err = ei.value
    assert err.key == key, str(err)
    assert rule in err.rule, str(err)
    if line is not None:
        assert err.source is not None and err.source.endswith(f"tiny.yaml:{line}"), str(err)


def test_duration_factor_below_two_is_refused(tmp_path: Path) -> None:
    text = TINY.replace("    weight: 1\n", "    weight: 1\n    duration_factor: 1.5\n")
    with pytest.raises(ConfigError, match="at least twice the straight-line time"):
        load_campaign(_spec(tmp_path, text))


# ---------------------------------------------------------------------------------------------
# generation
# ---------------------------------------------------------------------------------------------


def test_generation_is_a_function_of_spec_and_index(tmp_path: Path) -> None:
    c = load_campaign(_spec(tmp_path))
    again = load_campaign(_spec(tmp_path, TINY + "\n# a comment changes nothing\n", "b.yaml"))
    assert c.spec_hash == again.spec_hash
    more = load_campaign(_spec(tmp_path, TINY.replace("scenarios: 50", "scenarios: 99"), "c.yaml"))
    assert more.spec_hash == c.spec_hash  # a campaign extended keeps its first scenarios
    reseeded = load_campaign(_spec(tmp_path, TINY.replace("seed: 7", "seed: 8"), "d.yaml"))
    assert reseeded.spec_hash != c.spec_hash
    gs = [generate(c, i) for i in range(12)]
    assert [generate(again, i) for i in range(12)] == gs
    assert len({g.seed for g in gs}) == 12
    assert {g.family for g in gs} == {"pair", "strict-tolerance"}
    assert generate(reseeded, 0).scenario != gs[0].scenario


def test_assumption_families_pass_their_check_and_record_it() -> None:
    c = load_campaign(ROOT / "config" / "campaigns" / "nominal.yaml")
    for i in range(30):
        g = generate(c, i)
        fam = c.family(g.family)
        if fam.accept == "product" and g.attempts < fam.max_attempts:
            assert g.product_ok, (i, g.violations)
        if fam.accept == "paper" and g.attempts < fam.max_attempts:
            assert g.paper_ok, (i, g.violations)
        n = len(g.scenario.agents)
        assert 2 <= n <= 6


def test_adversarial_families_break_what_they_name() -> None:
    c = load_campaign(ROOT / "config" / "campaigns" / "adversarial.yaml")
    seen: dict[str, bool] = {}
    for i in range(80):
        g = generate(c, i)
        assert g.breaks is not None
        if g.break_detected is not None:
            seen[g.breaks] = seen.get(g.breaks, True) and g.break_detected
    assert set(seen) >= {"starts", "goals", "goals_clear", "obstacle_spacing", "obstacle_speed"}
    assert all(seen.values()), seen


def test_scenario_yaml_reads_back_equal(tmp_path: Path) -> None:
    c = load_campaign(ROOT / "config" / "campaigns" / "adversarial.yaml")
    for i in range(20):
        sc = generate(c, i).scenario
        p = tmp_path / f"{i}.yaml"
        p.write_text(scenario_yaml(sc, header="test"))
        back, _ = load_scenario(p)
        assert back == sc


def test_flatten_metrics_takes_any_new_metric() -> None:
    flat = flatten_metrics(
        {
            "min_separation_m": 5.0,
            "reached": [True, False],
            "time_to_goal_s": [3.0, None],
            "guard_ticks": {"safety_brake": 2},
            "stall_time_s": 1.5,
            "guarantee": {"holds": True, "why": "ok"},
        }
    )
    assert flat["m_reached__n_true"] == 1 and flat["m_time_to_goal_s__n_null"] == 1
    assert flat["m_guard_ticks__safety_brake"] == 2 and flat["m_stall_time_s"] == 1.5
    assert flat["m_guarantee__holds"] == 1 and json.loads(flat["m_reached"]) == [True, False]
    assert flatten_metrics({"min_separation_m": math.inf})["m_min_separation_m"] is None
    for bad in ({"x": math.nan}, {"x": [1.0, math.nan]}):
        with pytest.raises(ValueError):  # a NaN becomes an exception row, never a stored value
            flatten_metrics(bad)


# ---------------------------------------------------------------------------------------------
# the bound
# ---------------------------------------------------------------------------------------------


def test_clopper_pearson_upper_bound() -> None:
    assert rate_text(0, 10_000) == "0/10000 (< 3.0e-4 at 95%)"
    assert clopper_pearson_upper(0, 10_000) == pytest.approx(1 - 0.05 ** (1 / 10_000), rel=1e-9)
    # 1 in 10: P(X <= 1 | 10, p) = 0.05 at p = 0.39416 (tables of the exact binomial bound)
    assert clopper_pearson_upper(1, 10) == pytest.approx(0.39416, abs=5e-5)
    for k, n in ((3, 1000), (17, 200), (199, 200)):
        ub = clopper_pearson_upper(k, n)
        assert k / n < ub < 1.0
        assert math.exp(_log_binom_cdf(k, n, ub)) == pytest.approx(0.05, rel=1e-6)
    assert clopper_pearson_upper(5, 5) == 1.0
    with pytest.raises(ValueError):
        clopper_pearson_upper(3, 2)


# ---------------------------------------------------------------------------------------------
# real campaigns
# ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def local_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("local")
    out = tmp / "out"
    r = _campaign("run", str(_spec(tmp)), "--out", str(out), "--workers", "2", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "ran 50, 50 stored" in r.stdout
    return out


def test_local_pool_campaign_stores_every_scenario_once(local_run: Path) -> None:
    rows = _rows(local_run)
    assert sorted(int(r["idx"]) for r in rows) == list(range(50))  # type: ignore[call-overload]
    statuses = {r["status"] for r in rows}
    assert "exception" not in statuses, [r["error"] for r in rows if r["error"]]
    assert len({r["worker"] for r in rows}) == 2  # two warm processes ran them all
    for r in rows:
        assert r["m_d_m"] == 4.0 and r["m_min_separation_ok"] in (0, 1)
        assert r["m_guard_ticks__accel_saturated"] is not None
        assert r["violations"] is not None and r["accepted"] in (0, 1)
        if r["family"] == "strict-tolerance":
            assert r["status"] == "not_arrived" and r["failed"] == 1 and r["scenario_file"]
        elif r["status"] == "ok":
            assert r["failed"] == 0 and r["scenario_file"] is None
    # pandas / DuckDB read it as a plain SQLite table
    db = sqlite3.connect(local_run / "results.sqlite")
    (n,) = db.execute("select count(*) from scenarios where family = 'pair'").fetchone()
    assert 0 < n < 50


def test_report_counts_bounds_plots_and_replays(local_run: Path) -> None:
    r = _campaign("report", str(local_run))
    assert r.returncode == 0, r.stderr
    md = (local_run / "report" / "report.md").read_text()
    rows = _rows(local_run)
    late = sum(x["status"] == "not_arrived" for x in rows)
    viol = sum(x["status"] == "violation" for x in rows)
    assert rate_text(viol, 50) in md and rate_text(late, 50) in md
    assert "| strict-tolerance |" in md and "| pair |" in md
    assert "fts-scenario run " in md
    for png in ("min_separation.png", "time_to_goal.png", "final_error.png"):
        assert (local_run / "report" / png).stat().st_size > 1000
        assert png in md
    assert "<table>" in (local_run / "report" / "report.html").read_text()


def test_failing_scenario_yaml_replays_its_metrics_exactly(local_run: Path, tmp_path: Path) -> None:
    rows = [r for r in _rows(local_run) if r["failed"]]
    assert rows
    row = rows[0]
    yaml_path = local_run / str(row["scenario_file"])
    text = yaml_path.read_text()
    assert f"seed: {row['seed']}" in text and "fts-scenario run" in text
    rep = subprocess.run(
        [sys.executable, "-m", "sim_bridge.cli", "run", str(yaml_path), "--out", str(tmp_path),
         "--no-figures", "--no-progress"],
        env=ENV, capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert rep.returncode in (0, 4), rep.stderr
    replayed = flatten_metrics(json.loads((tmp_path / "metrics.json").read_text()))
    # a column another row introduced is NULL in this one (SQLite's "absent")
    stored = {
        k: v for k, v in row.items() if k.startswith("m_") and (v is not None or k in replayed)
    }
    replayed.pop("m_wall_time_s")
    stored.pop("m_wall_time_s")
    assert replayed == stored


def _start(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    fh = log.open("wb")
    return subprocess.Popen(
        cmd, env=ENV, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True
    )


def _stop(p: subprocess.Popen[bytes]) -> None:
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGTERM)
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=20)


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[str]:
    """A real ``dask scheduler`` and two ``dask worker`` processes on 127.0.0.1."""
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    dask = [sys.executable, "-m", "dask"]
    procs = [
        _start([*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
               tmp_path / "scheduler.log")
    ]  # fmt: skip
    try:
        for k in range(2):
            procs.append(
                _start(
                    [*dask, "worker", address, "--host", "127.0.0.1", "--nworkers", "1",
                     "--nthreads", "1", "--no-dashboard", "--local-directory",
                     str(tmp_path / f"w{k}")],
                    tmp_path / f"worker{k}.log",
                )
            )  # fmt: skip
        from distributed import Client

        def two_workers() -> bool:
            for p in procs:
                assert p.poll() is None, (tmp_path / "scheduler.log").read_text()
            try:
                with Client(address, timeout="5s") as cl:
                    return len(cl.scheduler_info()["workers"]) == 2
            except OSError:
                return False

        wait_for(two_workers, 120, "a Dask scheduler with two workers", every_s=0.5)
        yield address
    finally:
        for p in reversed(procs):
            _stop(p)


def test_dask_cluster_gives_the_local_results(
    local_run: Path, dask_cluster: str, tmp_path: Path
) -> None:
    out = tmp_path / "dask"
    r = _campaign("run", str(local_run / "campaign.yaml"), "--out", str(out), "--scheduler",
                  dask_cluster, "--no-progress")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "ran 50, 50 stored" in r.stdout
    dask_rows, local_rows = _rows(out), _rows(local_run)
    assert len({x["worker"] for x in dask_rows}) == 2
    assert {x["worker"] for x in dask_rows}.isdisjoint({x["worker"] for x in local_rows})
    assert deterministic(dask_rows) == deterministic(local_rows)


def test_killed_campaign_resumes_without_losing_or_repeating(tmp_path: Path) -> None:
    spec = _spec(tmp_path, TINY.replace("scenarios: 50", "scenarios: 24"))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "sim_bridge.campaign.cli", "run", str(spec), "--out", str(out),
           "--workers", "2", "--no-progress"]  # fmt: skip
    p = _start(cmd, tmp_path / "first.log")
    try:

        def stored() -> int:
            if not (out / "results.sqlite").exists():
                return 0
            with sqlite3.connect(out / "results.sqlite", timeout=30) as db:
                try:
                    return int(db.execute("select count(*) from scenarios").fetchone()[0])
                except sqlite3.OperationalError:
                    return 0

        wait_for(lambda: stored() >= 4, 240, "4 scenarios stored", every_s=0.2)
        os.killpg(p.pid, signal.SIGKILL)  # the main process and its workers, mid-run
        p.wait(timeout=20)
    finally:
        _stop(p)
    before = {int(r["idx"]) for r in _rows(out)}  # type: ignore[call-overload]
    assert 4 <= len(before) < 24, "killed too late to test a resume"
    r = _campaign("run", str(spec), "--out", str(out), "--workers", "2", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert f"ran {24 - len(before)}, 24 stored" in r.stdout
    idx = [int(x["idx"]) for x in _rows(out)]  # type: ignore[call-overload]
    assert sorted(idx) == list(range(24))
    again = _campaign("run", str(spec), "--out", str(out), "--no-progress")
    assert "ran 0, 24 stored" in again.stdout


def test_a_directory_of_another_campaign_is_refused(local_run: Path, tmp_path: Path) -> None:
    other = _spec(tmp_path, TINY.replace("seed: 7", "seed: 9"))
    r = _campaign("run", str(other), "--out", str(local_run), "--no-progress")
    assert r.returncode == 2 and "holds campaign" in r.stderr
