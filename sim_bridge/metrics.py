"""metrics.json and the trajectory record (npz): one format for fts-scenario, fts-sim and fts-swarm.

metrics.json keys: scenario, n_class_a, n_class_b, d_m, min_separation_m (true distance, every
pair involving a class-A agent, all time), min_separation_aa_m, min_separation_ab_m,
final_goal_error_m (per class-A agent), reached, time_to_goal_s (null where not reached),
sim_time_s, wall_time_s, agent_steps; plus Delta_e, reach_tolerance_m, assumption_violations,
guard_ticks (how often each guard of the law acted, agent-ticks) and min_separation_ok.

Files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

# Keys the issues require, in order (tests check them).
REQUIRED_KEYS = (
    "scenario",
    "n_class_a",
    "n_class_b",
    "d_m",
    "min_separation_m",
    "min_separation_aa_m",
    "min_separation_ab_m",
    "final_goal_error_m",
    "reached",
    "time_to_goal_s",
    "sim_time_s",
    "wall_time_s",
    "agent_steps",
)


def _num(x: float) -> float | None:
    """JSON has no inf/NaN: a separation never measured (no pair ever in range) is null."""
    return float(x) if math.isfinite(x) else None


def metrics_dict(
    *,
    scenario: str,
    n_class_a: int,
    n_class_b: int,
    d_m: float,
    Delta_e: float,
    tolerance_m: float,
    min_aa_m: float,
    min_ab_m: float,
    final_goal_error_m: Any,
    reached: Any,
    time_to_goal_s: list[float | None],
    sim_time_s: float,
    wall_time_s: float,
    agent_steps: int,
    violations: list[str] | None = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    min_all = min(min_aa_m, min_ab_m)
    out: dict[str, Any] = {
        "scenario": scenario,
        "n_class_a": int(n_class_a),
        "n_class_b": int(n_class_b),
        "d_m": float(d_m),
        "min_separation_m": _num(min_all),
        "min_separation_aa_m": _num(min_aa_m),
        "min_separation_ab_m": _num(min_ab_m),
        "final_goal_error_m": [round(float(e), 6) for e in final_goal_error_m],
        "reached": [bool(r) for r in reached],
        "time_to_goal_s": [None if t is None else round(float(t), 3) for t in time_to_goal_s],
        "sim_time_s": round(float(sim_time_s), 3),
        "wall_time_s": round(float(wall_time_s), 3),
        "agent_steps": int(agent_steps),
        "Delta_e": float(Delta_e),
        "reach_tolerance_m": float(tolerance_m),
        "min_separation_ok": bool(min_all >= d_m),
        "assumption_violations": list(violations or []),
    }
    if extra:
        out.update(extra)
    return out


def write_json_atomic(path: str | Path, data: dict[str, Any]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, p)


def write_npz_atomic(path: str | Path, **arrays: Any) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.stem + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, p)
