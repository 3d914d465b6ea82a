"""The batch simulator: a scenario run end to end with the core law (no second copy of any
equation), the paper plant (eq. 1) or the autopilot plant, wind, class-B bodies and bounded
sensing error. Deterministic for a given seed.

Time (issue 3 item 3): the plant is integrated at ``plant_rate_hz`` with fixed steps; the
controller runs at ``law.control_rate_hz`` and its command is held between ticks (zero-order
hold), like a real loop. Each tick is two-phase: every agent computes from the same snapshot,
then all states advance.

Ground truth is the referee: separations are measured on the true positions at every plant step
(for every pair that was within R_c at the tick), never on estimates.

Two engines (docs/batch.md): ``compiled`` (default, ``sim_bridge.tick``: ~2e5 agent-steps of
ticks, at most 10 simulated seconds, per numba call) and ``reference`` (``_run_reference``, this module's
readable loop); the same set-up (``_setup``) and the same trajectories for a seed.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from guidance.errors import ConfigError
from guidance.law import FLAG_NAMES, ControlMemory, Law, make_law, warm_up
from guidance.liveness import Liveness
from guidance.mapping import setpoint_from_state
from guidance.neighbours import find_neighbours, gather
from guidance.observer import ObserverState
from guidance.sensing import SensingError

from . import tick
from .metrics import metrics_dict, write_json_atomic
from .obstacles import ObstacleSet, obstacle_states
from .plant import Plant
from .scenario import Scenario, Violation, check_assumptions
from .tick import TickState
from .trajectory import Trajectory, pair_minima
from .wind import _KINDS as WIND_KINDS
from .wind import WindField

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


Engine = Literal["compiled", "reference"]
ENGINES = ("compiled", "reference")
_REC_KEYS = ("t", "pa", "pb", "rh", "uh", "ut", "uid", "acc", "spd", "wg", "ms")


@dataclass
class _Setup:
    """What both engines start from (one place, so they cannot drift apart)."""

    sc: Scenario
    law: Law
    n: int
    m: int
    obst: ObstacleSet
    goals: F64
    wind: WindField
    sens: SensingError
    plant: Plant
    dt: float
    sub: int
    h: float
    ticks: int
    rec_every: int
    tol: float
    flag_bits: NDArray[np.int64]
    flag_hist: NDArray[np.int64]
    live: Liveness  # no-progress detection and escape (D21), state shared by both engines


def _setup(sc: Scenario, seed: int | None, record_every_s: float | None) -> _Setup:
    p = sc.law
    law = make_law(p)
    warm_up(law)
    n = len(sc.agents)
    obst = sc.obstacle_set()
    m = obst.count
    sens = SensingError(
        sc.sensing.model,
        p.eps_s if sc.sensing.pos_bound_m is None else sc.sensing.pos_bound_m,
        p.eps_s if sc.sensing.vel_bound_mps is None else sc.sensing.vel_bound_mps,
        n_observers=n,
        n_targets=n + m,
        seed=sc.seed if seed is None else seed,
        walk_step=sc.sensing.walk_step,
    )
    plant = Plant(
        sc.plant, sc.starts(), np.zeros((n, 2)), w_av_mps=p.w_av_vec, delta_w_mps=p.delta_w
    )
    dt = 1.0 / p.control_rate_hz
    sub = round(sc.plant_rate_hz / p.control_rate_hz)
    if record_every_s is not None and not (record_every_s > 0.0 and math.isfinite(record_every_s)):
        raise ConfigError("record_every_s", record_every_s, "must be a finite number > 0")
    rate = sc.record_rate_hz if record_every_s is None else 1.0 / record_every_s
    flag_bits = np.array(list(FLAG_NAMES), dtype=np.int64)
    return _Setup(
        sc=sc,
        law=law,
        n=n,
        m=m,
        obst=obst,
        goals=sc.goals(),
        wind=sc.wind_field(),
        sens=sens,
        plant=plant,
        dt=dt,
        sub=sub,
        h=dt / sub,
        ticks=math.ceil(sc.duration_s / dt - 1e-9),
        rec_every=max(1, round(p.control_rate_hz / rate)),
        tol=sc.tolerance_m,
        flag_bits=flag_bits,
        # ticks per flags value, decoded at the end
        flag_hist=np.zeros(2 * int(flag_bits.max()), np.int64),
        live=Liveness(law, n),
    )


def run_scenario(
    sc: Scenario,
    seed: int | None = None,
    progress: Callable[[float], None] | None = None,
    engine: Engine = "compiled",
    record_every_s: float | None = None,
    check: bool = True,
    threads: int = 1,
) -> RunResult:
    """Run ``sc``; ``progress(sim_time_s)`` is called about once per simulated second
    (``reference``) or once per compiled chunk (at most 10 simulated seconds).

    ``engine``: ``compiled`` (``sim_bridge.tick``: the ticks between progress points in one
    numba call) or ``reference`` (this module's readable Python/NumPy loop); both give the same
    trajectories for a seed (tests/test_tick.py). ``record_every_s``: record interval [s]
    (default: the scenario's ``record_rate_hz``). ``check``: run ``check_assumptions`` for
    ``RunResult.violations`` (the CLI has them already). ``threads``: the compiled engine runs
    the agents in up to that many blocks on as many threads (numba ``prange``; at most one per
    ``tick.MIN_BLOCK_AGENTS`` agents; default 1, see docs/batch.md); the same trajectories at
    any count."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    su = _setup(sc, seed, record_every_s)
    wall0 = time.perf_counter()
    if engine == "reference":
        out = _run_reference(su, progress)
    else:
        out = _run_compiled(su, progress, tick.threads_for(su.n, threads))
    wall = time.perf_counter() - wall0
    rec, t, k, last_out, min_aa, min_ab = out
    n, m, p, goals, tol = su.n, su.m, sc.law, su.goals, su.tol
    values = np.arange(su.flag_hist.size)
    guard_counts = [int(su.flag_hist[(values & bit) != 0].sum()) for bit in su.flag_bits]
    final = rec["pos_final"]
    final_err = np.hypot(*(final - goals).T)
    reached = (final_err <= tol) & (t - last_out >= min(sc.hold_s, t))
    ttg: list[float | None] = [float(last_out[i] + su.dt) if reached[i] else None for i in range(n)]
    traj = Trajectory(
        source="fts-scenario",
        t_s=rec["t"],
        pos_a_m=rec["pa"],
        pos_b_m=rec["pb"] if m else np.zeros((rec["t"].shape[0], 0, 2)),
        min_sep_m=rec["ms"],
        goals_m=goals,
        agent_ids=tuple(a.id for a in sc.agents),
        obstacle_ids=tuple(su.obst.ids),
        d_m=p.d_m,
        d_s=p.d_s,
        R_c=p.R_c,
        Delta_e=p.Delta_e,
        r_hat_m=rec["rh"],
        u_hat_mps=rec["uh"],
        u_true_mps=rec["ut"],
        u_id_mps=rec["uid"],
        accel_mps2=rec["acc"],
        speed_mps=rec["spd"],
        wind_goal_dev_mps=rec["wg"],
        starts_m=sc.starts(),
    )
    return RunResult(
        scenario=sc,
        trajectory=traj,
        min_sep_aa_m=min_aa,
        min_sep_ab_m=min_ab,
        final_goal_error_m=final_err,
        reached=reached,
        time_to_goal_s=ttg,
        sim_time_s=t,
        wall_time_s=wall,
        agent_steps=(k + 1) * n,
        guard_ticks={
            name: int(c) for name, c in zip(FLAG_NAMES.values(), guard_counts, strict=True)
        },
        violations=check_assumptions(sc) if check else [],
        stalled=su.live.stalled,
        stall_time_s=su.live.stall_time_s,
    )


_RunOut = tuple[dict[str, F64], float, int, F64, float, float]


def _run_reference(su: _Setup, progress: Callable[[float], None] | None) -> _RunOut:
    """The readable reference: one Python iteration per control tick, NumPy around the law."""
    sc, law, p = su.sc, su.law, su.sc.law
    n, m, obst, goals, wind, sens, plant = su.n, su.m, su.obst, su.goals, su.wind, su.sens, su.plant
    dt, sub, h, ticks, rec_every, tol = su.dt, su.sub, su.h, su.ticks, su.rec_every, su.tol
    w_av = np.asarray(p.w_av, dtype=np.float64)
    obs = ObserverState.start(plant.pos_m)  # r_hat(0) = y(0), Thm 4
    mem = ControlMemory.initial(n)
    everyone = np.arange(n)
    last_out = np.zeros(n)  # last time each agent was outside the tolerance
    seps = SeparationTracker(n)
    sub_a = np.zeros((sub, n, 2))  # positions at the plant steps of one control period
    sub_b = np.zeros((sub, m, 2))
    rec: dict[str, list[F64]] = {k: [] for k in _REC_KEYS}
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
        found = idx >= 0
        dpos, dvel = sens.draw(everyone, np.where(found, idx, 0), mask=found, tick=k)
        nb.pos_m[...] += dpos
        nb.vel_mps[...] += dvel
        # liveness (D21): the goal the law is given this tick
        goal_eff = su.live.goal(obs.r_hat_m, goals, nb.pos_m, nb.vel_mps, nb.mask, t, dt)
        out, mem = law(obs.r_hat_m, obs.u_hat_mps, obs.e_m, goal_eff, nb, dt, mem)
        su.flag_hist += np.bincount(out.flags, minlength=su.flag_hist.size)[: su.flag_hist.size]
        obs = obs.with_command(out.accel_mps2)
        vel_sp, acc_sp = setpoint_from_state(obs.u_hat_mps, out.accel_mps2, p.w_av_vec)

        # --- ground truth: separations and goal errors at this tick ---
        ii, kk = np.nonzero(found)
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

    arrays = {key: np.asarray(np.stack(v), dtype=np.float64) for key, v in rec.items()}
    arrays["pos_final"] = plant.pos_m.copy()
    return arrays, t, k, last_out, seps.min_aa, seps.min_ab


def _run_compiled(
    su: _Setup, progress: Callable[[float], None] | None, threads: int = 1
) -> _RunOut:
    """``sim_bridge.tick.TickState.run`` over chunks of ~2e5 agent-steps (at most 10 s
    simulated), the agents in ``threads`` blocks."""
    sc, law, p = su.sc, su.law, su.sc.law
    n, m, goals = su.n, su.m, su.goals
    dt, sub, h, ticks, rec_every = su.dt, su.sub, su.h, su.ticks, su.rec_every
    w = su.wind
    st = TickState(n, m, sub=sub, threads=threads)
    st.pos[:] = su.plant.pos_m
    st.vel[:] = su.plant.vel_mps
    st.r_hat[:] = su.plant.pos_m  # r_hat(0) = y(0), u_hat(0) = 0 (Thm 4)
    fp = np.zeros(tick.FP_SIZE)
    fp[tick.FP_DT], fp[tick.FP_H], fp[tick.FP_RC] = dt, h, p.R_c
    fp[tick.FP_WAVX], fp[tick.FP_WAVY] = p.w_av_vec
    pl = su.plant
    fp[tick.FP_TAU] = pl.tau_s
    fp[tick.FP_RES_SCALE] = pl.residual_max_mps / max(pl.delta_w_mps, 1e-9)
    fp[tick.FP_ALPHA] = 1.0 - np.exp(-h / pl.tau_s)
    fp[tick.FP_WX], fp[tick.FP_WY] = w.w_av
    fp[tick.FP_OX], fp[tick.FP_OY] = w.offset
    fp[tick.FP_WS] = w.delta_w * w.amplitude
    fp[tick.FP_DRIFT], fp[tick.FP_OMEGA] = w.drift_mps, w.omega_rad_s
    fp[tick.FP_POS_BOUND] = su.sens.pos_bound_m
    fp[tick.FP_VEL_BOUND] = su.sens.vel_bound_mps
    fp[tick.FP_WALK_STEP] = su.sens.walk_step
    fp[tick.FP_TOL], fp[tick.FP_HOLD], fp[tick.FP_CLEAR] = su.tol, sc.hold_s, 2.0 * p.R_c
    ip = np.zeros(tick.IP_SIZE, np.int64)
    ip[tick.IP_SUB], ip[tick.IP_REC_EVERY], ip[tick.IP_TICKS] = sub, rec_every, ticks
    ip[tick.IP_PLANT] = 0 if sc.plant == "paper" else 1
    ip[tick.IP_WIND] = WIND_KINDS[w.kind]
    ip[tick.IP_SENS], ip[tick.IP_SEED] = su.sens.code, su.sens.seed
    ip[tick.IP_STOP] = int(sc.stop_when_reached)
    walk_p, walk_v = su.sens.walk_state()
    truth = np.array([math.inf, math.inf, math.inf])
    prof = np.zeros(tick.PR_SIZE, np.int64)  # cycles per stage (fts-bench reads its own)
    # ticks per call: ~2e5 agent-steps (a fraction of a second of wall time, so progress and
    # Ctrl-C stay prompt), at most 10 simulated seconds; whole records
    per_call = min(2e5 / n, 10.0 * p.control_rate_hz)
    chunk = max(rec_every, rec_every * round(per_call / rec_every))
    # the whole record allocated once (each chunk writes its rows in place: no concatenation)
    n_recs = ticks // rec_every + 1
    full = {
        key: np.empty((n_recs, *shape))
        for key, shape in (
            ("t", ()), ("pa", (n, 2)), ("pb", (m, 2)), ("rh", (n, 2)), ("uh", (n, 2)),
            ("ut", (n, 2)), ("uid", (n, 2)), ("acc", (n, 2)), ("spd", (n,)), ("wg", (n,)),
            ("ms", ()),
        )
    }  # fmt: skip
    done = 0
    k0 = 0
    k = 0
    t = 0.0
    next_progress = 1.0
    while True:
        k1 = min(k0 + chunk, ticks + 1)
        c = k1 - k0
        kk = np.arange(k0, k1)
        t_tick = np.asarray(kk * dt, np.float64)
        t_sub = np.asarray(
            (t_tick[:, None] + np.arange(sub)[None, :] * h) + h, np.float64
        )  # as the reference path
        pb_tick, vb_tick = obstacle_states(su.obst, t_tick)
        pb_sub = obstacle_states(su.obst, t_sub.reshape(-1))[0].reshape(c, sub, m, 2)
        rec = {key: full[key][done:] for key in _REC_KEYS}  # this chunk writes from here
        k, stopped, n_rec = st.run(
            law.c_array, fp, ip, k0, k1, goals, su.live.state, pb_tick, vb_tick, pb_sub,
            walk_p, walk_v, truth, su.flag_hist, prof, rec,
        )  # fmt: skip
        done += n_rec
        t = k * dt
        if progress is not None and t >= next_progress:  # after each chunk
            progress(t)
            next_progress = math.floor(t) + 1.0
        if stopped:
            break
        k0 = k1
    arrays = {key: full[key][:done] for key in _REC_KEYS}
    arrays["pos_final"] = st.pos.copy()
    return arrays, t, k, st.last_out.copy(), float(truth[tick.TR_AA]), float(truth[tick.TR_AB])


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
