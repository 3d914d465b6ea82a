"""fts-bench suite ``scenario``: paper scenario 5 (48 agents) for 720 simulated seconds at the
law's 50 Hz control rate, plant at 100 Hz, in the batch simulator (issue 3's target: <= 10 s)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .batch import run_scenario
from .scenario import load_scenario

PAPER5 = Path(__file__).resolve().parents[1] / "config" / "scenarios" / "paper-5.yaml"


def run_scenario_suite(quick: bool = False) -> dict[str, Any]:
    seconds = 60.0 if quick else 720.0
    sc, _ = load_scenario(PAPER5, [f"duration_s={seconds}", "stop_when_reached=false"])
    res = run_scenario(sc)  # the first call also compiles (cached on disk); timed below is wall
    return {
        "scenario5_wall_s": round(res.wall_time_s, 3),
        "scenario5_sim_s": round(res.sim_time_s, 1),
        "scenario5_agent_steps_per_s": round(res.agent_steps / res.wall_time_s),
        "scenario5_min_separation_m": round(min(res.min_sep_aa_m, res.min_sep_ab_m), 3),
    }
