"""The batch simulator's compiled tick (issue 14): controller ticks and plant substeps between
two progress points (recorded samples written as they fall) run in one numba call over
preallocated arrays (``TickState``), with no Python per tick.

Per control tick k (t = k dt), with the arithmetic of the reference path (``sim_bridge.batch``,
``engine="reference"``), so the two give the same trajectories bit for bit:

1. ``neighbours``: the body list (class A at its true positions and ground velocities, then
   class B) and the cell list over it (``guidance.neighbours.build_cells_into``); per agent
   the search (``query_cells``: the same bodies in the same order as ``find_neighbours``);
2. ``observer``: eq. (18) over dt (``guidance.observer._observer_rows``), then e = y - r_hat;
3. ``sensing``: the bounded error (``guidance.sensing``, the counter-based generator keyed by
   (seed, stream, tick, observer, target)) drawn only for the neighbours found;
4. ``liveness`` (D21, ``guidance.liveness.liveness_rows``): the goal the law is given;
5. ``law``: ``guidance.law._law_rows``, THE law (no copy);
6. ``truth``: ground-truth minima over the pairs found at the tick (``pair_minima``'s
   semantics: the tick's positions, then every plant substep until the next tick), goal errors;
7. ``wind``, ``plant``: ``sub`` substeps of the plant (eq. 1 or the autopilot model,
   ``sim_bridge.plant``) in the wind (``sim_bridge.wind.wind_at``), command held;
8. ``record`` every ``rec_every`` ticks; the early stop.

Steps 1-7 are per agent, in blocks of agents (``*_rows(..., i0, i1)``): two passes per tick
(A: the last substeps' minima and the search; B: steps 2-7), serial parts between. ``_ticks``
runs the blocks one after the other, ``_ticks_parallel`` on threads (``prange``), with the same
results (docs/batch.md). Both are compiled without numba's reference counting
(``guidance.law.njit_no_refcount``): they allocate nothing; ``TickState.run`` grows the
neighbour buffers between calls. Class-B states are precomputed for the chunk in Python
(``sim_bridge.obstacles.obstacle_states``, vectorised). CPU cycles per stage are counted
(``prof``, ``PROF_STAGES``) for ``fts-bench tick``'s breakdown.
"""

from __future__ import annotations

import math
import types as pytypes
from collections.abc import Callable
from typing import Any, cast

import numba
import numpy as np
from llvmlite import ir  # type: ignore[import-untyped]
from numba import njit, prange, types
from numba.core import cgutils
from numba.extending import intrinsic
from numpy.typing import NDArray

from guidance.law import _law_rows, njit_no_refcount
from guidance.liveness import liveness_rows
from guidance.neighbours import build_cells_into, cells_capacity, hypot_gt, query_cells
from guidance.observer import _observer_rows
from guidance.sensing import (
    BIAS_TICK,
    MODEL_CODES,
    STREAM_POS,
    STREAM_VEL,
    disc_of_key,
    key_of,
    key_prefix,
    sensing_error,
)

from .wind import _wind_kernel, wind_at

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B1 = NDArray[np.bool_]

# float parameters (array ``fp``)
FP_DT, FP_H, FP_RC, FP_WAVX, FP_WAVY = 0, 1, 2, 3, 4
FP_TAU, FP_RES_SCALE, FP_ALPHA = 5, 6, 7  # autopilot plant: tau, residual scale, 1 - exp(-h/tau)
FP_WX, FP_WY, FP_OX, FP_OY, FP_WS, FP_DRIFT, FP_OMEGA = 8, 9, 10, 11, 12, 13, 14  # wind
FP_POS_BOUND, FP_VEL_BOUND, FP_WALK_STEP = 15, 16, 17  # sensing
FP_TOL, FP_HOLD, FP_CLEAR = 18, 19, 20  # goal tolerance, hold_s, goals-clear radius
FP_SIZE = 21
# int parameters (array ``ip``)
IP_SUB, IP_REC_EVERY, IP_TICKS, IP_PLANT, IP_WIND, IP_SENS, IP_SEED, IP_STOP = range(8)
IP_SIZE = 8
# truth accumulators (array ``truth``)
TR_AA, TR_AB, TR_INTERVAL = 0, 1, 2
# per-stage cycle counters (array ``prof``, accumulated by ``_ticks``; ``fts-bench tick``)
PROF_STAGES = (
    "observer", "neighbours", "sensing", "liveness", "law", "truth", "record", "wind", "plant",
)  # fmt: skip
PR_OBSERVER, PR_NEIGHBOURS, PR_SENSING, PR_LIVENESS, PR_LAW = 0, 1, 2, 3, 4
PR_TRUTH, PR_RECORD, PR_WIND, PR_PLANT = 5, 6, 7, 8
PR_SIZE = len(PROF_STAGES)
_UNIFORM, _BIAS = MODEL_CODES["uniform"], MODEL_CODES["bias"]  # sensing models (compiled in)
MIN_BLOCK_AGENTS = 256  # run_scenario: no more threads than one per this many agents
# what ``_ticks`` returns: reached k1, stopped (run over), needs bigger neighbour buffers
ST_DONE, ST_STOPPED, ST_GROW = 0, 1, 2


def _cycles_typer(typingctx: Any) -> tuple[Any, Any]:
    def codegen(context: Any, builder: Any, sig: Any, args: Any) -> Any:
        fnty = ir.FunctionType(ir.IntType(64), [])
        fn = cgutils.get_or_insert_function(  # type: ignore[no-untyped-call]
            builder.module, fnty, "llvm.readcyclecounter"
        )
        return builder.call(fn, [])

    return types.int64(), codegen


cycles = cast("Callable[[], int]", intrinsic(_cycles_typer))
"""The CPU's cycle counter (``llvm.readcyclecounter``: rdtsc on x86), in compiled code: a few
ns per read, for the per-stage breakdown of the real tick (ratios only; not a clock)."""


def threads_for(n: int, threads: int) -> int:
    """The blocks (threads) a run of n agents gets when ``threads`` are asked for: at most one
    per ``MIN_BLOCK_AGENTS`` agents (a smaller block's pass is shorter than the threads'
    start and wait), at least 1."""
    return max(1, min(threads, n // MIN_BLOCK_AGENTS))


def parallel_threads() -> int:
    """The thread count of a parallel run (``--threads`` not given a number): numba's
    (``NUMBA_NUM_THREADS``, default the CPU count)."""
    return int(numba.get_num_threads())


class TickState:
    """The arrays the compiled tick works on, allocated once per run (N agents, M bodies), and
    the call (``run``). ``threads``: the agents are split into that many blocks, run in
    parallel (numba ``prange``) when > 1; the same trajectories either way (each block works on
    its own agents; minima are reduced exactly after)."""

    def __init__(self, n: int, m: int, k_cap: int = 8, sub: int = 2, threads: int = 1) -> None:
        def z() -> F64:
            return np.zeros((n, 2))

        self.n, self.m = n, m
        self.pos, self.vel, self.last_wind = z(), z(), z()
        self.r_hat, self.u_hat, self.e, self.a = z(), z(), z(), z()
        self.u_id_prev, self.u_id_dot = z(), z()
        self.has_prev = np.zeros(n, np.bool_)
        self.goal_eff = z()
        self.r_new, self.u_new = z(), z()
        self.pos_all = np.zeros((n + m, 2))
        self.vel_all = np.zeros((n + m, 2))
        self.wbuf = z()
        self.vel_tick, self.wind_tick = z(), z()  # vel and last_wind at the tick (the record)
        self.last_out = np.zeros(n)
        # law outputs
        self.speed = np.zeros(n)
        self.direction, self.u_id, self.udot, self.acc = z(), z(), z(), z()
        self.flags = np.zeros(n, np.int64)
        self.nearest = np.zeros(n)
        self.count = np.zeros(n, np.int64)
        self.ok = np.zeros(n, np.bool_)
        self.counts = np.zeros(n, np.int64)
        # the law's error gains, for the observer's next step on the same e (NaN: unknown)
        self.gain_1, self.gain_2 = np.full(n, math.nan), np.full(n, math.nan)
        # the cell list's arrays (guidance.neighbours.build_cells_into), over n + m bodies
        self.cell_finite = np.zeros(n + m, np.bool_)
        self.cell_bad = np.zeros(n + m, np.int64)
        self.cell_cid = np.zeros(n + m, np.int64)
        self.cell_start = np.zeros(cells_capacity(n + m), np.int64)
        self.cell_fill = np.zeros(cells_capacity(n + m), np.int64)
        self.cell_members = np.zeros(n + m, np.int64)
        # blocks of agents: bounds, per-block largest count and cycle counters
        self.threads = max(1, min(int(threads), max(n, 1)))
        nb = self.threads
        self.blocks = np.array([b * n // nb for b in range(nb + 1)], np.int64)
        self.kmaxs = np.zeros(nb, np.int64)
        self.bprof = np.zeros((nb, PR_SIZE), np.int64)
        self.amin = np.full((n, 2), math.inf)  # per-agent minima (A-A, A-B) of one phase
        self.sub_pos = np.zeros((max(sub, 1), n, 2))  # positions after each plant substep
        self.alloc(k_cap)

    def alloc(self, k_cap: int) -> None:
        n = self.pos.shape[0]
        self.idx = -np.ones((n, k_cap), np.int64)
        self.nbr_pos = np.zeros((n, k_cap, 2))
        self.nbr_vel = np.zeros((n, k_cap, 2))
        self.nbr_mask = np.zeros((n, k_cap), np.bool_)
        # the safety filter's rows (D18), per block
        self.law_scratch = np.zeros((self.threads, 3, max(k_cap, 1)))

    def run(
        self, carr: NDArray[np.void], fp: F64, ip: I64, k0: int, k1: int, goals: F64,
        live_state: F64, pb_tick: F64, vb_tick: F64, pb_sub: F64, walk_p: F64, walk_v: F64,
        truth: F64, hist: I64, prof: I64, rec: dict[str, F64],
    ) -> tuple[int, bool, int]:  # fmt: skip
        """Ticks k0 .. k1-1 (at most; stops after the tick ``ip[IP_TICKS]`` or when the run
        is done); obstacle arrays indexed from k0; ``rec`` the record rows by key (t, pa, pb,
        rh, uh, ut, uid, acc, spd, wg, ms); ``prof`` (``PR_SIZE``,) gets the CPU cycles of each
        stage added (``PROF_STAGES``). Returns (last tick run, stopped, records written). A tick
        that finds more neighbours than the buffers hold comes back here to grow them."""
        fn = _ticks_parallel if self.threads > 1 else _ticks
        k, n_rec = k0, 0
        while True:
            c = k - k0
            k, status, n_rec, kmax = fn(
                carr, fp, ip, k, k1, self.pos, self.vel, self.last_wind, self.r_hat, self.u_hat,
                self.e, self.a, self.gain_1, self.gain_2, self.u_id_prev, self.u_id_dot, self.has_prev, goals,
                self.goal_eff, live_state, self.r_new, self.u_new, self.pos_all, self.vel_all,
                self.wbuf, self.vel_tick, self.wind_tick, self.last_out, self.speed, self.direction, self.u_id, self.udot,
                self.acc, self.flags, self.nearest, self.count, self.ok, self.counts, self.idx,
                self.nbr_pos, self.nbr_vel, self.nbr_mask, self.cell_finite, self.cell_bad,
                self.cell_cid, self.cell_start, self.cell_fill, self.cell_members,
                self.law_scratch, self.blocks, self.kmaxs, self.bprof, self.amin, self.sub_pos,
                n_rec, pb_tick[c:], vb_tick[c:], pb_sub[c:], walk_p, walk_v, truth, hist, prof,
                rec["t"], rec["pa"], rec["pb"], rec["rh"], rec["uh"], rec["ut"], rec["uid"],
                rec["acc"], rec["spd"], rec["wg"], rec["ms"],
            )  # fmt: skip
            prof += self.bprof.sum(axis=0)  # the blocks' cycles
            self.bprof[:] = 0
            if status != ST_GROW:
                return int(k), status == ST_STOPPED, int(n_rec)
            self.alloc(max(int(kmax), 2 * self.idx.shape[1]))


# ------------------------------------------------------------------------------------ rows
# Each works on agents i0 .. i1-1 (a block) and touches only their rows (and reads the
# others'), so blocks can run in any order, or at once.


@njit_no_refcount
def stage_bodies(
    plant: int, pos: F64, vel: F64, last_wind: F64, w_av_x: float, w_av_y: float,
    res_scale: float, pb: F64, vb: F64, pos_all: F64, vel_all: F64, vel_tick: F64,
    wind_tick: F64,
) -> None:  # fmt: skip
    """Class A (true position, ground velocity = the plant's position rate in the last wind)
    then class B, as one body list; the plant's vel and last_wind at the tick kept too (the
    plant pass moves them before the record and the stop test read them)."""
    n = pos.shape[0]
    for i in range(n):
        pos_all[i, 0], pos_all[i, 1] = pos[i, 0], pos[i, 1]
        vel_tick[i, 0], vel_tick[i, 1] = vel[i, 0], vel[i, 1]
        wind_tick[i, 0], wind_tick[i, 1] = last_wind[i, 0], last_wind[i, 1]
        if plant == 0:
            vel_all[i, 0] = vel[i, 0] + last_wind[i, 0]
            vel_all[i, 1] = vel[i, 1] + last_wind[i, 1]
        else:
            vel_all[i, 0] = vel[i, 0] + res_scale * (last_wind[i, 0] - w_av_x)
            vel_all[i, 1] = vel[i, 1] + res_scale * (last_wind[i, 1] - w_av_y)
    for b in range(pb.shape[0]):
        pos_all[n + b, 0], pos_all[n + b, 1] = pb[b, 0], pb[b, 1]
        vel_all[n + b, 0], vel_all[n + b, 1] = vb[b, 0], vb[b, 1]


@njit_no_refcount
def query_rows(
    pos_all: F64, radius: float, finite: B1, bad: I64, minx: float, miny: float, cell: float,
    nx: int, ny: int, reach: int, start: I64, members: I64, idx: I64, counts: I64, i0: int,
    i1: int, pending: bool, sub: int, sub_pos: F64, pb_sub: F64, truth: F64, amin: F64,
    bprof: I64,
) -> int:  # fmt: skip
    """The cell-list search (``query_cells``, the order of ``find_neighbours``) for agents
    i0 .. i1-1 into ``idx`` (as far as it holds); returns the largest count. ``pending``:
    first the ground-truth pair minima after the last tick's plant substeps over the block's
    last pairs (``sub_min_rows``; its rows of idx are still the last tick's until searched)."""
    if pending:  # the block's rows of idx are the last tick's until the search below
        sub_min_rows(sub, sub_pos, pb_sub, idx, counts, truth, amin, bprof, i0, i1)
    kmax = 0
    for i in range(i0, i1):
        c = query_cells(
            pos_all, i, radius, True, finite, bad, minx, miny, cell, nx, ny, reach, start,
            members, idx[i],
        )  # fmt: skip
        counts[i] = c
        kmax = max(kmax, c)
    return kmax


@njit_no_refcount
def observer_rows(
    carr: NDArray[np.void], pos: F64, r_hat: F64, u_hat: F64, e: F64, a: F64, dt: float,
    r_new: F64, u_new: F64, i0: int, i1: int, gain_1: F64, gain_2: F64,
) -> None:  # fmt: skip
    """Eq. (18) over dt with the held e and a, then the new sample: e = y - r_hat. The gains
    of e are the law's of the last tick (same e)."""
    _observer_rows(carr, r_hat, u_hat, e, a, dt, r_new, u_new, i0, i1, gain_1, gain_2)
    for i in range(i0, i1):
        r_hat[i, 0], r_hat[i, 1] = r_new[i, 0], r_new[i, 1]
        u_hat[i, 0], u_hat[i, 1] = u_new[i, 0], u_new[i, 1]
        e[i, 0] = pos[i, 0] - r_hat[i, 0]
        e[i, 1] = pos[i, 1] - r_hat[i, 1]


@njit_no_refcount
def sensing_rows(
    pos_all: F64, vel_all: F64, idx: I64, counts: I64, model: int, seed: int, tick: int,
    pos_bound: float, vel_bound: float, walk_p: F64, walk_v: F64, walk_step: float,
    nbr_pos: F64, nbr_vel: F64, nbr_mask: B1, i0: int, i1: int,
) -> None:  # fmt: skip
    """Gather the neighbours found, each with its sensing error (drawn only for those). The
    stateless models (uniform, bias) hash each observer's key prefix once (``key_prefix``;
    the same draws as ``sensing_error``'s). The walk's state is per pair (row i)."""
    keyed = model == _UNIFORM or model == _BIAS
    key_tick = BIAS_TICK if model == _BIAS else tick
    for i in range(i0, i1):
        c = counts[i]
        pre_p = key_prefix(seed, STREAM_POS, key_tick, i)
        pre_v = key_prefix(seed, STREAM_VEL, key_tick, i)
        for k in range(idx.shape[1]):
            if k >= c:
                nbr_mask[i, k] = False
                continue
            j = idx[i, k]
            nbr_mask[i, k] = True
            if keyed:
                epx, epy = 0.0, 0.0
                evx, evy = 0.0, 0.0
                if pos_bound != 0.0:
                    epx, epy = disc_of_key(key_of(pre_p, j), pos_bound)
                if vel_bound != 0.0:
                    evx, evy = disc_of_key(key_of(pre_v, j), vel_bound)
            else:
                epx, epy = sensing_error(
                    model, seed, STREAM_POS, tick, i, j, pos_bound, walk_p, walk_step
                )
                evx, evy = sensing_error(
                    model, seed, STREAM_VEL, tick, i, j, vel_bound, walk_v, walk_step
                )
            nbr_pos[i, k, 0] = pos_all[j, 0] + epx
            nbr_pos[i, k, 1] = pos_all[j, 1] + epy
            nbr_vel[i, k, 0] = vel_all[j, 0] + evx
            nbr_vel[i, k, 1] = vel_all[j, 1] + evy


@njit(cache=True)
def _hyp_limit(d: float) -> float:
    """The squared distance beyond which hypot exceeds d (with a 1e-9 margin); inf for inf."""
    return d * d * (1.0 + 1e-9)


@njit_no_refcount
def pair_min_rows(
    pos: F64, pb: F64, idx: I64, counts: I64, truth: F64, amin: F64, i0: int, i1: int
) -> None:
    """``pair_minima`` at one instant over the pairs (i, idx[i, k]) of agents i0 .. i1-1: the
    smallest class A - class A and class A - class B distances (``math.hypot``) of each agent
    folded into amin[i] (``fold_minima`` then folds them into ``truth``). A pair is hypot'ed
    only when its square could beat a minimum it would change (a margin of 1e-9 over the
    rounding of the square, ~1e-16): the same minima, bit for bit."""
    n = pos.shape[0]
    for i in range(i0, i1):
        m_aa, m_ab = amin[i, 0], amin[i, 1]
        lim_aa = _hyp_limit(max(min(truth[TR_AA], m_aa), min(truth[TR_INTERVAL], m_aa, m_ab)))
        lim_ab = _hyp_limit(max(min(truth[TR_AB], m_ab), min(truth[TR_INTERVAL], m_aa, m_ab)))
        for k in range(counts[i]):
            j = idx[i, k]
            if j < n:
                dx, dy = pos[i, 0] - pos[j, 0], pos[i, 1] - pos[j, 1]
                if not dx * dx + dy * dy <= lim_aa:
                    continue
                d = math.hypot(dx, dy)
                if d < m_aa:
                    m_aa = d
            else:
                b = j - n
                dx, dy = pos[i, 0] - pb[b, 0], pos[i, 1] - pb[b, 1]
                if not dx * dx + dy * dy <= lim_ab:
                    continue
                d = math.hypot(dx, dy)
                if d < m_ab:
                    m_ab = d
            lim_aa = _hyp_limit(max(min(truth[TR_AA], m_aa), min(truth[TR_INTERVAL], m_aa, m_ab)))
            lim_ab = _hyp_limit(max(min(truth[TR_AB], m_ab), min(truth[TR_INTERVAL], m_aa, m_ab)))
        amin[i, 0], amin[i, 1] = m_aa, m_ab


@njit_no_refcount
def fold_minima(amin: F64, truth: F64) -> None:
    """The agents' minima into ``truth`` (A-A, A-B, the record interval's), amin reset to inf."""
    for i in range(amin.shape[0]):
        m_aa, m_ab = amin[i, 0], amin[i, 1]
        if m_aa < truth[TR_AA]:
            truth[TR_AA] = m_aa
        if m_ab < truth[TR_AB]:
            truth[TR_AB] = m_ab
        if m_aa < truth[TR_INTERVAL]:
            truth[TR_INTERVAL] = m_aa
        if m_ab < truth[TR_INTERVAL]:
            truth[TR_INTERVAL] = m_ab
        amin[i, 0] = amin[i, 1] = math.inf


@njit_no_refcount
def agent_rows(
    carr: NDArray[np.void], fp: F64, ip: I64, k: int, t: float, pos: F64, r_hat: F64,
    u_hat: F64, e: F64, a: F64, gain_1: F64, gain_2: F64, u_id_prev: F64, u_id_dot: F64, has_prev: B1, goals: F64,
    goal_eff: F64, live_state: F64, r_new: F64, u_new: F64, pos_all: F64, vel_all: F64,
    last_out: F64, speed: F64, direction: F64, u_id: F64, udot: F64, acc: F64, flags: I64,
    nearest: F64, count: I64, ok: B1, counts: I64, idx: I64, nbr_pos: F64, nbr_vel: F64,
    nbr_mask: B1, scratch: F64, walk_p: F64, walk_v: F64, truth: F64, amin: F64,
    bprof: I64, i0: int, i1: int,
) -> None:  # fmt: skip
    """Tick k for agents i0 .. i1-1, after the neighbour search: observer, sensing, liveness
    (D21), the law (``guidance.law._law_rows``: THE law), the controller memory, the ground
    truth at the tick (pair minima into amin, goal tolerance). Cycles into bprof."""
    dt = fp[FP_DT]
    c0 = cycles()
    if k > 0:
        observer_rows(carr, pos, r_hat, u_hat, e, a, dt, r_new, u_new, i0, i1, gain_1, gain_2)
    c1 = cycles()
    sensing_rows(
        pos_all, vel_all, idx, counts, ip[IP_SENS], ip[IP_SEED], k, fp[FP_POS_BOUND],
        fp[FP_VEL_BOUND], walk_p, walk_v, fp[FP_WALK_STEP], nbr_pos, nbr_vel, nbr_mask, i0, i1,
    )  # fmt: skip
    c2 = cycles()
    liveness_rows(
        carr, r_hat, goals, nbr_pos, nbr_vel, nbr_mask, t, dt, live_state, goal_eff, i0, i1
    )
    c3 = cycles()
    _law_rows(
        carr, r_hat, u_hat, e, goal_eff, nbr_pos, nbr_vel, nbr_mask,
        dt if math.isfinite(dt) else 0.0, u_id_prev, u_id_dot, has_prev, speed, direction,
        u_id, udot, acc, flags, nearest, count, ok, scratch[0], scratch[1], scratch[2], i0, i1,
        gain_1, gain_2,
    )  # fmt: skip
    for i in range(i0, i1):
        u_id_prev[i, 0], u_id_prev[i, 1] = u_id[i, 0], u_id[i, 1]
        u_id_dot[i, 0], u_id_dot[i, 1] = udot[i, 0], udot[i, 1]
        has_prev[i] = ok[i]
        a[i, 0], a[i, 1] = acc[i, 0], acc[i, 1]
    c4 = cycles()
    n = pos.shape[0]  # the tick's positions from the body list (the plant pass moves pos)
    pair_min_rows(pos_all[:n], pos_all[n:], idx, counts, truth, amin, i0, i1)
    for i in range(i0, i1):
        if hypot_gt(pos[i, 0] - goals[i, 0], pos[i, 1] - goals[i, 1], fp[FP_TOL]):
            last_out[i] = t
    bprof[PR_OBSERVER] += c1 - c0
    bprof[PR_SENSING] += c2 - c1
    bprof[PR_LIVENESS] += c3 - c2
    bprof[PR_LAW] += c4 - c3
    bprof[PR_TRUTH] += cycles() - c4


@njit_no_refcount
def plant_rows(
    fp: F64, ip: I64, t: float, pos: F64, vel: F64, last_wind: F64, u_hat: F64, acc: F64,
    sub_pos: F64, bprof: I64, i0: int, i1: int,
) -> None:  # fmt: skip
    """``sub`` plant steps of h over one control period with the command held
    (v_sp = u_hat + w_av, a_sp = a: ``guidance.mapping``), in the wind at each step's start
    (``sim_bridge.wind.wind_at``, into last_wind), for agents i0 .. i1-1; positions after each
    step into sub_pos[s] (for the ground truth)."""
    h = fp[FP_H]
    wax, way = fp[FP_WAVX], fp[FP_WAVY]
    hh = 0.5 * h * h
    kind, sc, tau, alpha = ip[IP_WIND], fp[FP_RES_SCALE], fp[FP_TAU], fp[FP_ALPHA]
    for s in range(ip[IP_SUB]):
        ts = t + s * h
        c0 = cycles()
        for i in range(i0, i1):
            last_wind[i, 0], last_wind[i, 1] = wind_at(
                pos[i, 0], pos[i, 1], ts, kind, fp[FP_WX], fp[FP_WY], fp[FP_OX], fp[FP_OY],
                fp[FP_WS], fp[FP_DRIFT], fp[FP_OMEGA],
            )  # fmt: skip
        c1 = cycles()
        for i in range(i0, i1):
            wx, wy = last_wind[i, 0], last_wind[i, 1]
            if ip[IP_PLANT] == 0:  # eq. (1)
                pos[i, 0] = pos[i, 0] + h * (vel[i, 0] + wx) + hh * acc[i, 0]
                pos[i, 1] = pos[i, 1] + h * (vel[i, 1] + wy) + hh * acc[i, 1]
                vel[i, 0] = vel[i, 0] + h * acc[i, 0]
                vel[i, 1] = vel[i, 1] + h * acc[i, 1]
            else:  # autopilot: lag to v_sp with feed-forward, bounded wind residual
                pos[i, 0] = pos[i, 0] + h * (vel[i, 0] + sc * (wx - wax))
                pos[i, 1] = pos[i, 1] + h * (vel[i, 1] + sc * (wy - way))
                tx = (u_hat[i, 0] + wax) + tau * acc[i, 0]
                ty = (u_hat[i, 1] + way) + tau * acc[i, 1]
                vel[i, 0] = vel[i, 0] + alpha * (tx - vel[i, 0])
                vel[i, 1] = vel[i, 1] + alpha * (ty - vel[i, 1])
            sub_pos[s, i, 0], sub_pos[s, i, 1] = pos[i, 0], pos[i, 1]
        bprof[PR_WIND] += c1 - c0
        bprof[PR_PLANT] += cycles() - c1


@njit_no_refcount
def sub_min_rows(
    sub: int, sub_pos: F64, pb_sub: F64, idx: I64, counts: I64, truth: F64, amin: F64,
    bprof: I64, i0: int, i1: int,
) -> None:  # fmt: skip
    """The ground-truth pair minima after each plant substep, for agents i0 .. i1-1."""
    c0 = cycles()
    for s in range(sub):
        pair_min_rows(sub_pos[s], pb_sub[s], idx, counts, truth, amin, i0, i1)
    bprof[PR_TRUTH] += cycles() - c0


# ------------------------------------------------------------------------------------ ticks


def _ticks_py(
    carr: NDArray[np.void], fp: F64, ip: I64, k0: int, k1: int,
    pos: F64, vel: F64, last_wind: F64, r_hat: F64, u_hat: F64, e: F64, a: F64,
    gain_1: F64, gain_2: F64,
    u_id_prev: F64, u_id_dot: F64, has_prev: B1, goals: F64, goal_eff: F64, live_state: F64,
    r_new: F64, u_new: F64, pos_all: F64, vel_all: F64, wbuf: F64, vel_tick: F64,
    wind_tick: F64, last_out: F64,
    speed: F64, direction: F64, u_id: F64, udot: F64, acc: F64, flags: I64, nearest: F64,
    count: I64, ok: B1, counts: I64,
    idx: I64, nbr_pos: F64, nbr_vel: F64, nbr_mask: B1,
    cell_finite: B1, cell_bad: I64, cell_cid: I64, cell_start: I64, cell_fill: I64,
    cell_members: I64, law_scratch: F64, blocks: I64, kmaxs: I64, bprof: I64, amin: F64,
    sub_pos: F64, n_rec: int,
    pb_tick: F64, vb_tick: F64, pb_sub: F64, walk_p: F64, walk_v: F64,
    truth: F64, hist: I64, prof: I64,
    rec_t: F64, rec_pa: F64, rec_pb: F64, rec_rh: F64, rec_uh: F64, rec_ut: F64,
    rec_uid: F64, rec_acc: F64, rec_spd: F64, rec_wg: F64, rec_ms: F64,
) -> tuple[int, int, int, int]:  # fmt: skip
    """Ticks k0 .. k1-1 (``TickState.run``); obstacle arrays indexed from k0. Returns (last
    tick run, status ``ST_*``, records written so far, the largest neighbour count of the last
    search): ``ST_GROW`` when tick k found more neighbours than the buffers hold (nothing of
    tick k was done but the search, run again after the growth). Compiled twice: ``_ticks``
    (blocks one after the other) and ``_ticks_parallel`` (``prange`` over the blocks)."""
    n = pos.shape[0]
    nb = blocks.shape[0] - 1
    dt = fp[FP_DT]
    ticks = ip[IP_TICKS]
    rec_every = ip[IP_REC_EVERY]
    sub = ip[IP_SUB]
    wax, way = fp[FP_WAVX], fp[FP_WAVY]
    k = k0
    kmax = 0
    pending = False  # the last tick's substep minima still to take (in the next search pass)
    for k in range(k0, k1):
        t = k * dt
        c = k - k0
        # 1. neighbours (the cell list; first, so a tick that needs bigger buffers has done
        # nothing else when it returns for them: the observer does not depend on it)
        c0 = cycles()
        stage_bodies(
            ip[IP_PLANT], pos, vel, last_wind, wax, way, fp[FP_RES_SCALE], pb_tick[c],
            vb_tick[c], pos_all, vel_all, vel_tick, wind_tick,
        )  # fmt: skip
        nbad, minx, miny, cell, nx, ny, reach = build_cells_into(
            pos_all, fp[FP_RC], cell_finite, cell_bad, cell_cid, cell_start, cell_fill,
            cell_members,
        )  # fmt: skip
        c_prev = max(c - 1, 0)
        for b in prange(nb):
            kmaxs[b] = query_rows(
                pos_all, fp[FP_RC], cell_finite, cell_bad[:nbad], minx, miny, cell, nx, ny,
                reach, cell_start, cell_members, idx, counts, blocks[b], blocks[b + 1],
                pending, sub, sub_pos, pb_sub[c_prev], truth, amin, bprof[b],
            )  # fmt: skip
        if pending:
            fold_minima(amin, truth)
            pending = False
        kmax = 0
        for b in range(nb):
            kmax = max(kmax, kmaxs[b])
        if kmax > idx.shape[1]:
            return k, ST_GROW, n_rec, kmax
        c1 = cycles()
        prof[PR_NEIGHBOURS] += c1 - c0
        # 2.-6. per agent: observer, sensing, liveness, the law, ground truth at the tick,
        # then the plant over one control period, command held (not after the last tick)
        plant = k != ticks
        for b in prange(nb):
            agent_rows(
                carr, fp, ip, k, t, pos, r_hat, u_hat, e, a, gain_1, gain_2, u_id_prev,
                u_id_dot, has_prev,
                goals, goal_eff, live_state, r_new, u_new, pos_all, vel_all, last_out, speed,
                direction, u_id, udot, acc, flags, nearest, count, ok, counts, idx, nbr_pos,
                nbr_vel, nbr_mask, law_scratch[b], walk_p, walk_v, truth, amin,
                bprof[b], blocks[b], blocks[b + 1],
            )  # fmt: skip
            if plant:
                plant_rows(
                    fp, ip, t, pos, vel, last_wind, u_hat, acc, sub_pos, bprof[b], blocks[b],
                    blocks[b + 1],
                )  # fmt: skip
        c2 = cycles()
        worst_t = -math.inf
        for i in range(n):
            f = flags[i]
            if 0 <= f < hist.shape[0]:
                hist[f] += 1
            worst_t = max(worst_t, last_out[i])
        fold_minima(amin, truth)
        c3 = cycles()
        prof[PR_TRUTH] += c3 - c2
        if k % rec_every == 0:  # the tick's state (pos, vel from the body list / snapshot)
            r = n_rec
            rec_t[r] = t
            _wind_kernel(
                goals, t, ip[IP_WIND], fp[FP_WX], fp[FP_WY], fp[FP_OX], fp[FP_OY], fp[FP_WS],
                fp[FP_DRIFT], fp[FP_OMEGA], wbuf,
            )  # fmt: skip
            for i in range(n):
                for d in range(2):
                    rec_pa[r, i, d] = pos_all[i, d]
                    rec_rh[r, i, d] = r_hat[i, d]
                    rec_uh[r, i, d] = u_hat[i, d]
                    rec_ut[r, i, d] = vel_tick[i, d]
                    rec_uid[r, i, d] = u_id[i, d]
                    rec_acc[r, i, d] = acc[i, d]
                rec_spd[r, i] = speed[i]
                rec_wg[r, i] = math.hypot(wbuf[i, 0] - wax, wbuf[i, 1] - way)
            for b in range(pb_tick.shape[1]):
                rec_pb[r, b, 0], rec_pb[r, b, 1] = pb_tick[c, b, 0], pb_tick[c, b, 1]
            rec_ms[r] = truth[TR_INTERVAL]
            truth[TR_INTERVAL] = math.inf
            n_rec += 1
        prof[PR_RECORD] += cycles() - c3
        if not plant:
            return k, ST_STOPPED, n_rec, kmax
        if ip[IP_STOP] != 0 and t - worst_t >= fp[FP_HOLD] and t > 0:
            clear = True
            for b in range(pb_tick.shape[1]):
                for i in range(n):
                    dx = pb_tick[c, b, 0] - goals[i, 0]
                    dy = pb_tick[c, b, 1] - goals[i, 1]
                    if not math.sqrt(dx * dx + dy * dy) > fp[FP_CLEAR]:
                        clear = False
            if clear:  # the run ends at this tick: the plant's step is taken back
                for i in range(n):
                    pos[i, 0], pos[i, 1] = pos_all[i, 0], pos_all[i, 1]
                    vel[i, 0], vel[i, 1] = vel_tick[i, 0], vel_tick[i, 1]
                    last_wind[i, 0], last_wind[i, 1] = wind_tick[i, 0], wind_tick[i, 1]
                return k, ST_STOPPED, n_rec, kmax
        pending = True
    if pending:  # the last tick's substep minima (obstacle states of this chunk)
        for b in prange(nb):
            sub_min_rows(
                sub, sub_pos, pb_sub[k - k0], idx, counts, truth, amin, bprof[b], blocks[b],
                blocks[b + 1],
            )  # fmt: skip
        fold_minima(amin, truth)
    return k, ST_DONE, n_rec, kmax


def _renamed(fn: Any, name: str) -> Any:
    """fn under another name: numba's disk cache files a function by its qualified name and
    line, not its compile options, so the serial and the parallel compilations of one source
    need two names."""
    g = pytypes.FunctionType(fn.__code__, fn.__globals__, name, fn.__defaults__, fn.__closure__)
    g.__qualname__ = name
    return g


_ticks = njit_no_refcount(_renamed(_ticks_py, "_ticks"))
_jit: Any = njit
_ticks_parallel = _jit(cache=True, _nrt=False, parallel=True)(
    _renamed(_ticks_py, "_ticks_parallel")
)
