"""The ground-station tools as subprocesses against a live fleet: fts-sim + fts-guidance + Zenoh.

- fts-swarm flies a tiny 2-vehicle scenario (PX4); meanwhile fts-fleet --once --json reads the
  statuses, fts-goal moves v0's goal (flown: the simulator's ground truth ends there), a goal
  outside the geofence is refused by the service with its reason (exit 6, REFUSED), a spacing
  violation is refused locally with --strict, NaN / unknown vehicle are bad input (exit 2). The
  run ends with exit 0, metrics.json, the figures, and no process left.
- fts-swarm (ArduPilot): one fts-guidance child SIGKILLed -> everything stops, exit 8.
- fts-swarm: SIGINT -> everything stops, exit 130, no half-written file.
- fts-preflight on both dialects: arm + take-off to the bands, then land, against fts-sim with
  fts-guidance processes that wait for an engage command (their status is the witness); the
  fleet is tests/system/fleet.py's LiveFleet.
"""

from __future__ import annotations

import json
import math
import os
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from guidance.exitcodes import ExitCode
from tests.helpers import wait_for
from tests.system.fleet import LiveFleet, SwarmRun, tool

ROOT = Path(__file__).resolve().parents[2]
LAW = {
    "d_m": 1.0, "eps_s": 0.5, "delta_e": 0.5, "d_s": 3.0, "R_c": 10.0, "d_r": 3.5, "k_1": 4.0,
    "Delta_e": 0.3, "speed_max": 8.0, "velocity_max": 10.0, "accel_max": 6.0,
    "w_av": [0.4, 0.2], "delta_w": 0.3,
}  # fmt: skip
AGENTS = [
    {"id": "v0", "start": [-15.0, -5.0], "goal": [15.0, -5.0], "altitude_m": 5.0},
    {"id": "v1", "start": [15.0, 5.0], "goal": [-15.0, 5.0], "altitude_m": 6.0},
]
NEW_GOAL_V0 = (12.0, 26.0)  # 34 m from v1's goal (>= 2 R_c), 17 m from o1 (>= R_c + delta_e)


def scenario(tmp: Path, duration_s: float = 90.0) -> Path:
    sc = {
        "schema_version": 1, "name": "tools-2", "duration_s": duration_s, "hold_s": 1.0,
        "agents": AGENTS, "obstacles": [{"id": "o1", "motion": "constant", "start": [0.0, 14.0]}],
        "wind": {"kind": "constant"}, "sensing": {"model": "uniform"}, "law": LAW,
    }  # fmt: skip
    p = tmp / "scenario.yaml"
    p.write_text(yaml.safe_dump(sc))
    return p


def fleet_json(out: Path) -> list[dict[str, Any]]:
    r = tool("fleet", "--swarm", str(out), "--once", "--json", "--timeout", "2")
    assert r.returncode in (ExitCode.OK, ExitCode.UNREACHABLE), r.stderr
    return json.loads(r.stdout)  # type: ignore[no-any-return]


def test_swarm_px4_fleet_json_goals_flown_refused_metrics_figures(
    swarm: Callable[..., SwarmRun], tmp_path: Path
) -> None:
    run = swarm(scenario(tmp_path), "--dialect", "px4", "--timeout", "120")
    info = run.info()
    out = run.out

    def both_active() -> list[dict[str, Any]] | None:
        sts = fleet_json(out)
        return sts if len(sts) == 2 and all(s.get("active") for s in sts) else None

    sts = wait_for(both_active, 60.0, "both vehicles engaged")
    assert [s["id"] for s in sts] == ["v0", "v1"]
    for s in sts:
        assert s["autopilot"] == "px4" and s["mode"] == "OFFBOARD" and s["armed"] is True
        assert set(s["position"]) == {"north_m", "east_m", "down_m"}
        assert math.isfinite(s["distance_to_goal_m"]) and "heartbeat" in s["link_age_s"]
    # the table (no --json) names both vehicles
    r = tool("fleet", "--swarm", str(out), "--once")
    assert r.returncode == 0 and "v0" in r.stdout and "OFFBOARD" in r.stdout, r.stdout

    # a goal set: accepted, flown (checked on the ground truth at the end)
    r = tool("goal", "--swarm", str(out), "--vehicle", "v0", "--goal", *map(str, NEW_GOAL_V0))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "v0: accepted" in r.stdout
    # refused by the service (local checks skipped): the service's reason, exit 6 (REFUSED)
    r = tool("goal", "--swarm", str(out), "--vehicle", "v1", "--goal", "500", "0", "--no-check")
    assert r.returncode == ExitCode.REFUSED == 6, r.stdout + r.stderr
    assert "refused by the service" in r.stdout and "outside the geofence" in r.stdout
    # refused here: Assumption 3 with --strict (5 m from v0's new goal < 2 R_c), nothing sent
    r = tool("goal", "--swarm", str(out), "--vehicle", "v1", "--goal", "8", "13", "--strict")
    assert r.returncode == ExitCode.REFUSED and "refused (not sent)" in r.stdout
    assert "Assumption 3" in r.stdout
    # bad input: NaN, unknown vehicle -> exit 2 (BAD_INPUT) naming it
    r = tool("goal", "--swarm", str(out), "--vehicle", "v1", "--goal", "nan", "0")
    assert r.returncode == ExitCode.BAD_INPUT == 2 and "not finite" in r.stderr, r.stderr
    r = tool("goal", "--swarm", str(out), "--vehicle", "v9", "--goal", "1", "0")
    assert r.returncode == ExitCode.BAD_INPUT and "'v9'" in r.stderr and "v0, v1" in r.stderr, (
        r.stderr
    )

    rc = run.wait(120.0)
    text = run.text()
    assert rc == 0, text
    m = json.loads((out / "metrics.json").read_text())
    assert m["swarm"]["all_arrived"] is True and m["swarm"]["exit_code"] == 0
    assert m["min_separation_m"] >= LAW["d_m"] and m["n_class_a"] == 2
    tr = np.load(out / "sim" / "trajectories.npz")  # fts-sim's ground truth
    assert np.hypot(*(tr["pos_a_m"][-1, 0] - np.array(NEW_GOAL_V0))) < 1.0  # flown
    assert np.hypot(*(tr["pos_a_m"][-1, 1] - np.array(AGENTS[1]["goal"]))) < 1.0
    # scored against the goals flown (the changed one included), like the figures
    assert m["goals_changed_m"] == {"v0": list(NEW_GOAL_V0)} and m["reached"] == [True, True]
    assert max(m["final_goal_error_m"]) < LAW["Delta_e"]
    assert np.load(out / "trajectories.npz")["goals_m"][0].tolist() == list(NEW_GOAL_V0)
    for f in ("min_distance.png", "final_goal_error.png", "snapshots.png", "run.gif"):
        assert (out / f).stat().st_size > 1000, f
    assert all(rc == 0 for rc in m["swarm"]["child_exit_codes"].values()), m["swarm"]
    run.assert_nothing_left(info)


def test_swarm_ardupilot_child_killed_stops_everything(
    swarm: Callable[..., SwarmRun], tmp_path: Path
) -> None:
    run = swarm(scenario(tmp_path), "--dialect", "ardupilot", "--no-gif")
    info = run.info()
    wait_for(lambda: any(s.get("active") for s in fleet_json(run.out)), 60.0, "a vehicle engaged")
    os.kill(info["pids"]["v1"], signal.SIGKILL)
    rc = run.wait(60.0)  # stops by itself (a timeout, not a timing assertion)
    assert rc == ExitCode.CHILD_FAILED == 8, run.text()
    assert "v1 (exit code -9)" in run.text()
    m = json.loads((run.out / "metrics.json").read_text())
    assert (
        m["swarm"]["failed_children"] == ["v1"] and m["swarm"]["exit_code"] == ExitCode.CHILD_FAILED
    )
    assert m["dialect"] == "ardupilot"  # the simulator's ground truth was written on SIGTERM
    run.assert_nothing_left(info)


def test_swarm_sigint_stops_everything(swarm: Callable[..., SwarmRun], tmp_path: Path) -> None:
    run = swarm(scenario(tmp_path), "--no-gif")
    info = run.info()
    run.proc.send_signal(signal.SIGINT)
    rc = run.wait(45.0)
    assert rc == ExitCode.INTERRUPTED == 130, run.text()
    m = json.loads((run.out / "metrics.json").read_text())
    assert m["swarm"]["reason"] == "interrupted"
    run.assert_nothing_left(info)


# ---------------------------------------------------------------------------------- preflight


class Fleet:
    """fts-sim (2 vehicles) + two fts-guidance --no-engage, peered over Zenoh on 127.0.0.1."""

    def __init__(self, live: LiveFleet, dialect: str) -> None:
        from sim_bridge.scenario import load_scenario
        from tools.swarm import fleet_config

        scen = scenario(live.tmp)
        self.links = live.start_sim(scen, dialect, 2, sets=("sim.ekf_delay_s=0.3",))
        sc, _ = load_scenario(scen)
        self.zenoh = live.zenoh_endpoint("v0")
        cfg = fleet_config(
            sc, "pf", self.zenoh, {v: int(e["sysid"]) for v, e in self.links.items()}
        )
        self.cfg = live.write_config(cfg)
        for vid in ("v0", "v1"):
            live.spawn(vid, "--no-engage")

    def status(self) -> dict[str, dict[str, Any]]:
        r = tool("fleet", "--config", str(self.cfg), "--zenoh", self.zenoh, "--once", "--json")
        return {s["id"]: s for s in json.loads(r.stdout)} if r.stdout.strip() else {}


@pytest.mark.parametrize("dialect", ["px4", "ardupilot"])
def test_preflight_takeoff_to_bands_and_land(
    live_fleet: Callable[[str], LiveFleet], dialect: str
) -> None:
    f = Fleet(live_fleet(dialect), dialect)
    sts = wait_for(lambda: (s := f.status()) and len(s) == 2 and s, 40.0, "both statuses")
    assert not any(s["armed"] for s in sts.values())
    connect = [f"--connect=v0={f.links['v0']['gcs']}", f"--connect=v1={f.links['v1']['gcs']}"]
    r = tool("preflight", "takeoff", "--config", str(f.cfg), *connect, "--timeout", "40",
             timeout_s=90.0)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert "v0: ok: armed, took off" in r.stdout and "v1: ok: armed, took off" in r.stdout

    def at_bands() -> bool:
        s = f.status()
        return len(s) == 2 and all(
            s[v]["armed"] and abs(-s[v]["position"]["down_m"] - band) < 0.6
            for v, band in (("v0", 5.0), ("v1", 6.0))
        )

    wait_for(at_bands, 10.0, "both vehicles armed at their bands (status)")
    r = tool("preflight", "land", "--config", str(f.cfg), *connect, "--timeout", "40",
             timeout_s=90.0)  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("landed, disarmed") == 2, r.stdout
    wait_for(lambda: not any(s["armed"] for s in f.status().values()), 10.0, "disarmed")
