"""metrics.json: one format for fts-scenario, fts-sim and fts-swarm (the trajectory record is
``sim_bridge.trajectory``).

metrics.json keys: scenario, n_class_a, n_class_b, d_m, min_separation_m (true distance, every
pair involving a class-A agent while within R_c, all time; null if no pair ever came within R_c;
``sim_bridge.trajectory.pair_minima``), min_separation_aa_m, min_separation_ab_m,
final_goal_error_m (per class-A agent), reached, time_to_goal_s (null where not reached),
sim_time_s, wall_time_s, agent_steps; plus Delta_e, reach_tolerance_m, assumption_violations,
guard_ticks (how often each guard of the law acted, agent-ticks) and min_separation_ok;
``guarantee``: "applies" when the run was checked (fts-scenario) and broke none of Assumptions
3, 5 and the product's conditions S3-S6 (docs/safety.md), else "does not apply: <condition>:
<numbers>; ..." (or "not checked" where no check ran); ``stalled`` (per class-A agent: stalled
at the end, D21), ``stalled_count`` and ``stall_time_s`` (per agent, total time stalled) where
the run tracked them.

Files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .scenario import Scenario
from .trajectory import Trajectory, min_separation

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
    stalled: Any = None,
    stall_time_s: Any = None,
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
        "guarantee": guarantee_text(violations),
    }
    if stalled is not None and stall_time_s is not None:
        out["stalled"] = [bool(x) for x in stalled]
        out["stalled_count"] = int(sum(bool(x) for x in stalled))
        out["stall_time_s"] = [round(float(x), 3) for x in stall_time_s]
    if extra:
        out.update(extra)
    return out


def guarantee_text(violations: list[str] | None) -> str:
    """Whether the separation guarantee (true distance >= d_m) applies to a run: "applies" if
    the check found nothing, else "does not apply: " and every broken condition with its
    numbers; "not checked" when no check ran (``None``)."""
    if violations is None:
        return "not checked"
    if not violations:
        return "applies"
    return "does not apply: " + "; ".join(violations)


def write_json_atomic(path: str | Path, data: dict[str, Any]) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, p)


def trajectory_metrics(
    sc: Scenario, traj: Trajectory, wall_s: float, extra: dict[str, Any] | None = None
) -> dict[str, Any]:
    """metrics.json from a recorded trajectory (fts-sim, fts-swarm), scored against
    ``traj.goals_m``: separations by ``min_separation`` over the records (pairs within R_c),
    and an agent has reached its goal when it is within the tolerance at the end and has stayed
    within for ``hold_s`` (as sim_bridge.batch decides online)."""
    t, pos, n = traj.t_s, traj.pos_a_m, traj.n_a
    tol = sc.tolerance_m
    ttg: list[float | None]
    if len(t):
        err = np.linalg.norm(pos - traj.goals_m[None], axis=-1)  # (T, N)
        final: NDArray[np.float64] = err[-1]
        t_end = float(t[-1])
        out = err > tol
        last_out = np.array(
            [float(t[np.nonzero(out[:, i])[0][-1]]) if out[:, i].any() else -math.inf
             for i in range(n)]
        )  # fmt: skip
        reached = (final <= tol) & (t_end - last_out >= min(sc.hold_s, t_end))
        dt = float(t[1] - t[0]) if len(t) > 1 else 0.0
        ttg = [
            (max(0.0, float(last_out[i]) + dt) if math.isfinite(last_out[i]) else 0.0)
            if reached[i]
            else None
            for i in range(n)
        ]
    else:
        final = np.full(n, math.inf)
        reached = np.zeros(n, dtype=bool)
        ttg = [None] * n
        t_end = 0.0
    aa, ab = min_separation(pos, traj.pos_b_m, within_m=traj.R_c)
    return metrics_dict(
        scenario=sc.name,
        n_class_a=n,
        n_class_b=traj.n_b,
        d_m=sc.law.d_m,
        Delta_e=sc.law.Delta_e,
        tolerance_m=tol,
        min_aa_m=float(aa.min()) if aa.size else math.inf,
        min_ab_m=float(ab.min()) if ab.size else math.inf,
        final_goal_error_m=final,
        reached=reached,
        time_to_goal_s=ttg,
        sim_time_s=t_end,
        wall_time_s=wall_s,
        agent_steps=int(n * len(t)),
        extra=extra,
    )
