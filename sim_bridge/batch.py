"""The batch simulator: a scenario run end to end with the core law (no second copy of any
equation), the paper plant (eq. 1) or the autopilot plant, wind, class-B bodies and bounded
sensing error. Deterministic for a given seed.

Time (issue 3 item 3): the plant is integrated at ``plant_rate_hz`` with fixed steps; the
controller runs at ``law.control_rate_hz`` and its command is held between ticks (zero-order
hold), like a real loop. Each tick is two-phase: every agent computes from the same snapshot,
then all states advance.

Ground truth is the referee: separations are measured on the true positions at every plant step
(for every pair that was within R_c at the tick), never on estimates.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from guidance.law import FLAG_NAMES, ControlMemory, make_law, warm_up
from guidance.liveness import Liveness
from guidance.mapping import setpoint_from_state
from guidance.neighbours import find_neighbours, gather
from guidance.observer import ObserverState
from guidance.sensing import SensingError

from .metrics import metrics_dict, write_json_atomic
from .plant import Plant
from .scenario import Scenario, Violation, check_assumptions
from .trajectory import Trajectory, pair_minima

F64 = NDArray[np.float64]


@dataclass
class RunResult:
    """A finished run: its record (``trajectory``, source fts-scenario, at the record rate) and
    what metrics.json reports. min_sep_aa_m / min_sep_ab_m: smallest true distance between
    class-A agents / class A and class B, over the pairs within R_c at a tick, at every plant
    step (inf: no pair ever within R_c)."""

    scenario: Scenario
    trajectory: Trajectory
    min_sep_aa_m: float
    min_sep_ab_m: float
    final_goal_error_m: F64
    reached: NDArray[np.bool_]
    time_to_goal_s: list[float | None]
    sim_time_s: float
    wall_time_s: float
    agent_steps: int
    guard_ticks: dict[str, int]
    violations: list[Violation] = field(default_factory=list)
    stalled: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, bool))  # D21, at end
    stall_time_s: F64 = field(default_factory=lambda: np.zeros(0))  # D21, total per agent


def _goals_clear(pos_b: F64, goals: F64, radius_m: float) -> bool:
    """No class-B body within radius_m of any goal (a run does not stop while one may come back
    through the goals: the early stop waits for that)."""
    if pos_b.shape[0] == 0:
        return True
    d = np.linalg.norm(pos_b[:, None, :] - goals[None, :, :], axis=-1)
    return bool(d.min() > radius_m)


class SeparationTracker:
    """Smallest true distance over the pairs (agent ii, body jj) listed at the tick (bodies
    0..n-1 are class-A agents, n.. class-B), by ``sim_bridge.trajectory.pair_minima``, over
    the positions handed to ``update`` (the tick's, then the plant steps' until the next)."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.min_aa = math.inf
        self.min_ab = math.inf
        self._interval = math.inf
        self._ii = np.zeros(0, np.int64)
        self._jj = np.zeros(0, np.int64)

    def pairs(self, ii: NDArray[np.int64], jj: NDArray[np.int64]) -> None:
        self._ii, self._jj = ii.astype(np.int64), jj.astype(np.int64)

    def update(self, pos_a: F64, pos_b: F64) -> None:
        """pos_a (S, N, 2), pos_b (S, M, 2): S instants."""
        if self._ii.size == 0:
            return
        aa, ab = pair_minima(pos_a, pos_b, self._ii, self._jj)
        a, b = float(aa.min()), float(ab.min())
        self.min_aa = min(self.min_aa, a)
        self.min_ab = min(self.min_ab, b)
        self._interval = min(self._interval, a, b)

    def take_interval(self) -> float:
        v, self._interval = self._interval, math.inf
        return v


def run_scenario(
    sc: Scenario,
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
) -> RunResult:
    """Run ``sc``; ``progress(sim_time_s)`` is called about once per simulated second."""
    p = sc.law
    law = make_law(p)
    warm_up(law)
    n = len(sc.agents)
    obst = sc.obstacle_set()
    m = obst.count
    goals = sc.goals()
    wind = sc.wind_field()
    w_av = np.asarray(p.w_av, dtype=np.float64)
    rng_seed = sc.seed if seed is None else seed
    sens = SensingError(
        sc.sensing.model,
        p.eps_s if sc.sensing.pos_bound_m is None else sc.sensing.pos_bound_m,
        p.eps_s if sc.sensing.vel_bound_mps is None else sc.sensing.vel_bound_mps,
        n_observers=n,
        n_targets=n + m,
        seed=rng_seed,
        walk_step=sc.sensing.walk_step,
    )
    plant = Plant(
        sc.plant, sc.starts(), np.zeros((n, 2)), w_av_mps=p.w_av_vec, delta_w_mps=p.delta_w
    )
    obs = ObserverState.start(plant.pos_m)  # r_hat(0) = y(0), Thm 4
    mem = ControlMemory.initial(n)
    live = Liveness(law, n)  # no-progress detection and escape (D21)
    dt = 1.0 / p.control_rate_hz
    sub = round(sc.plant_rate_hz / p.control_rate_hz)
    h = dt / sub
    ticks = math.ceil(sc.duration_s / dt - 1e-9)
    rec_every = max(1, round(p.control_rate_hz / sc.record_rate_hz))
    everyone = np.arange(n)
    tol = sc.tolerance_m
    last_out = np.zeros(n)  # last time each agent was outside the tolerance
    seps = SeparationTracker(n)
    sub_a = np.zeros((sub, n, 2))  # positions at the plant steps of one control period
    sub_b = np.zeros((sub, m, 2))
    rec: dict[str, list[F64]] = {
        k: [] for k in ("t", "pa", "pb", "rh", "uh", "ut", "uid", "acc", "spd", "wg", "ms")
    }
    flag_bits = np.array(list(FLAG_NAMES), dtype=np.int64)
    flag_hist = np.zeros(
        2 * int(flag_bits.max()), np.int64
    )  # ticks per flags value, decoded at the end
    wall0 = time.perf_counter()
    next_progress = 1.0
    t = 0.0
    k = 0
    for k in range(ticks + 1):
        t = k * dt
        y = plant.pos_m
        if k > 0:
            obs = obs.advance(law, y, dt)
        pos_b, vel_b = obst.state(t)
        pos_all = np.vstack([plant.pos_m, pos_b]) if m else plant.pos_m
        vel_all = np.vstack([plant.ground_velocity(), vel_b]) if m else plant.ground_velocity()
        idx = find_neighbours(pos_all, everyone, p.R_c)  # what each agent's sensor can see
        nb = gather(pos_all, vel_all, idx)
        dpos, dvel = sens.draw(everyone, np.where(idx >= 0, idx, 0))
        nb.pos_m[...] += dpos
        nb.vel_mps[...] += dvel
        o_goal = live.goal(obs.r_hat_m, goals, nb.pos_m, nb.vel_mps, nb.mask, t, dt)
        out, mem = law(obs.r_hat_m, obs.u_hat_mps, obs.e_m, o_goal, nb, dt, mem)
        flag_hist += np.bincount(out.flags, minlength=flag_hist.size)[: flag_hist.size]
        obs = obs.with_command(out.accel_mps2)
        vel_sp, acc_sp = setpoint_from_state(obs.u_hat_mps, out.accel_mps2, p.w_av_vec)

        # --- ground truth: separations and goal errors at this tick ---
        ii, kk = np.nonzero(idx >= 0)
        jj = idx[ii, kk]

        seps.pairs(ii, jj)
        seps.update(plant.pos_m[None], pos_b[None])
        err = np.hypot(*(plant.pos_m - goals).T)
        last_out[err > tol] = t

        if k % rec_every == 0:
            rec["t"].append(np.array(t))
            rec["pa"].append(plant.pos_m.copy())
            rec["pb"].append(pos_b.copy())
            rec["rh"].append(obs.r_hat_m.copy())
            rec["uh"].append(obs.u_hat_mps.copy())
            rec["ut"].append(plant.vel_mps.copy())
            rec["uid"].append(out.u_id_mps.copy())
            rec["acc"].append(out.accel_mps2.copy())
            rec["spd"].append(out.speed_mps.copy())
            rec["wg"].append(np.hypot(*(wind(goals, t) - w_av).T))
            rec["ms"].append(np.array(seps.take_interval()))

        if progress is not None and t >= next_progress:
            progress(t)
            next_progress += 1.0
        if (
            sc.stop_when_reached
            and t - float(last_out.max()) >= sc.hold_s
            and t > 0
            and _goals_clear(pos_b, goals, 2.0 * p.R_c)
        ):
            break
        if k == ticks:
            break
        # --- advance the world over one control period, command held ---
        for s in range(sub):
            ts = t + s * h
            plant.step(vel_sp, acc_sp, wind(plant.pos_m, ts), h)
            sub_a[s] = plant.pos_m
            if m:
                # class-B bodies between ticks: their exact state (cheap for these motions)
                sub_b[s] = obst.state(ts + h)[0]
        seps.update(sub_a, sub_b)

    wall = time.perf_counter() - wall0
    values = np.arange(flag_hist.size)
    guard_counts = [int(flag_hist[(values & bit) != 0].sum()) for bit in flag_bits]
    final_err = np.hypot(*(plant.pos_m - goals).T)
    reached = (final_err <= tol) & (t - last_out >= min(sc.hold_s, t))
    ttg: list[float | None] = [float(last_out[i] + dt) if reached[i] else None for i in range(n)]

    def stack(key: str) -> F64:
        return np.asarray(np.stack(rec[key]), dtype=np.float64)

    traj = Trajectory(
        source="fts-scenario",
        t_s=stack("t"),
        pos_a_m=stack("pa"),
        pos_b_m=stack("pb") if m else np.zeros((len(rec["t"]), 0, 2)),
        min_sep_m=stack("ms"),
        goals_m=goals,
        agent_ids=tuple(a.id for a in sc.agents),
        obstacle_ids=tuple(obst.ids),
        d_m=p.d_m,
        d_s=p.d_s,
        R_c=p.R_c,
        Delta_e=p.Delta_e,
        r_hat_m=stack("rh"),
        u_hat_mps=stack("uh"),
        u_true_mps=stack("ut"),
        u_id_mps=stack("uid"),
        accel_mps2=stack("acc"),
        speed_mps=stack("spd"),
        wind_goal_dev_mps=stack("wg"),
        starts_m=sc.starts(),
    )
    return RunResult(
        scenario=sc,
        trajectory=traj,
        min_sep_aa_m=seps.min_aa,
        min_sep_ab_m=seps.min_ab,
        final_goal_error_m=final_err,
        reached=reached,
        time_to_goal_s=ttg,
        sim_time_s=t,
        wall_time_s=wall,
        agent_steps=(k + 1) * n,
        guard_ticks={
            name: int(c) for name, c in zip(FLAG_NAMES.values(), guard_counts, strict=True)
        },
        violations=check_assumptions(sc),
        stalled=live.stalled,
        stall_time_s=live.stall_time_s,
    )


def result_metrics(res: RunResult) -> dict[str, Any]:
    sc = res.scenario
    return metrics_dict(
        scenario=sc.name,
        n_class_a=len(sc.agents),
        n_class_b=res.trajectory.n_b,
        d_m=sc.law.d_m,
        Delta_e=sc.law.Delta_e,
        tolerance_m=sc.tolerance_m,
        min_aa_m=res.min_sep_aa_m,
        min_ab_m=res.min_sep_ab_m,
        final_goal_error_m=res.final_goal_error_m,
        reached=res.reached,
        time_to_goal_s=res.time_to_goal_s,
        sim_time_s=res.sim_time_s,
        wall_time_s=res.wall_time_s,
        agent_steps=res.agent_steps,
        violations=[str(v) for v in res.violations],
        stalled=res.stalled,
        stall_time_s=res.stall_time_s,
        extra={"guard_ticks": res.guard_ticks, "plant": sc.plant, "seed": sc.seed},
    )


def save_run(res: RunResult, out_dir: str | Path) -> Path:
    """Write DIR/metrics.json and DIR/trajectories.npz (``Trajectory.save``); returns DIR."""
    d = Path(out_dir)
    res.trajectory.save(d)
    write_json_atomic(d / "metrics.json", result_metrics(res))
    return d
