"""fts-bench suites of the batch simulator (dispatcher: ``tools/bench.py``).

``tick`` (``run_tick_suite``): the compiled full tick (``sim_bridge.tick.TickState.run``:
sensing error, observer, liveness, law, plant at 2 substeps, wind, ground truth) on a random
fleet at constant density (48 agents per km^2) for N = 48, 1000, 10000
(``batch_tick_agent_steps_per_s``: N -> agent-steps per second, median of 3, one thread, as
``fts-scenario`` runs by default; ``batch_tick_agent_steps_per_s_parallel``: N = 1000, 10000
with the agents in ``batch_tick_parallel_threads`` blocks on as many threads, as
``--threads N`` runs), and the share of each stage in the one-thread ticks
(``tick_stage_share``: "N/stage" -> fraction of the tick's CPU cycles, read inside the real
tick by its cycle counters, ``tick.PROF_STAGES``).

``scenario`` (``run_scenario_suite``): paper scenario 5 (48 agents) for 720 simulated seconds
(``scenario5_wall_s``: the loop alone, compiled tick) and the whole ``fts-scenario run
paper-5`` command with figures and GIF, as a user runs it (``paper5_command_wall_s``: wall time
of the process, interpreter start and numba cache load included).

Each suite returns a flat dict merged into fts-bench's JSON object.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from guidance.law import make_law, warm_up
from guidance.liveness import initial_state
from guidance.params import LawParams
from guidance.sensing import MODEL_CODES

from . import tick
from .batch import run_scenario
from .scenario import load_scenario

PAPER5 = Path(__file__).resolve().parents[1] / "config" / "scenarios" / "paper-5.yaml"
F64 = NDArray[np.float64]
I64 = NDArray[np.int64]


class _Fleet:
    """A random fleet at 48 agents per km^2 in the tick's arrays, flying to random goals."""

    def __init__(self, n: int, seed: int = 0, threads: int = 1) -> None:
        p = LawParams()
        self.law = make_law(p)
        warm_up(self.law)
        rng = np.random.default_rng(seed)
        side = 1000.0 * math.sqrt(n / 48.0)
        self.n = n
        self.st = tick.TickState(n, 0, sub=2, threads=threads)
        self.live = initial_state(n)  # liveness (D21), as batch.run_scenario's
        self.st.pos[:] = rng.uniform(-side / 2, side / 2, (n, 2))
        self.st.r_hat[:] = self.st.pos
        self.goals = rng.uniform(-side / 2, side / 2, (n, 2))
        dt = 1.0 / p.control_rate_hz
        fp = np.zeros(tick.FP_SIZE)
        fp[tick.FP_DT], fp[tick.FP_H], fp[tick.FP_RC] = dt, dt / 2, p.R_c
        fp[tick.FP_WAVX], fp[tick.FP_WAVY] = p.w_av_vec
        fp[tick.FP_WX], fp[tick.FP_WY] = p.w_av_vec
        fp[tick.FP_WS] = p.delta_w
        fp[tick.FP_DRIFT], fp[tick.FP_OMEGA] = 2.0, 0.05
        fp[tick.FP_POS_BOUND] = fp[tick.FP_VEL_BOUND] = p.eps_s
        fp[tick.FP_TOL], fp[tick.FP_HOLD], fp[tick.FP_CLEAR] = p.Delta_e, 10.0, 2 * p.R_c
        ip = np.zeros(tick.IP_SIZE, np.int64)
        ip[tick.IP_SUB], ip[tick.IP_REC_EVERY], ip[tick.IP_TICKS] = 2, 1 << 40, 1 << 40
        ip[tick.IP_WIND] = 1  # spatial
        ip[tick.IP_SENS] = MODEL_CODES["uniform"]
        self.fp, self.ip = fp, ip
        self.truth = np.full(3, math.inf)
        self.hist = np.zeros(4096, np.int64)
        self.prof = np.zeros(tick.PR_SIZE, np.int64)  # cycles per stage, summed over calls
        self.k = 1  # past the first tick: the observer runs
        self.walk = np.zeros((0, 0, 2))

    def run(self, ticks: int) -> float:
        """Wall seconds of ``ticks`` full ticks in one compiled call."""
        st, n = self.st, self.n
        e0 = np.zeros((ticks, 0, 2))
        es = np.zeros((ticks, 2, 0, 2))

        def r1(*shape: int) -> F64:  # one record row at most
            return np.zeros((1, *shape))

        rec = {
            "t": np.zeros(1), "pa": r1(n, 2), "pb": r1(0, 2), "rh": r1(n, 2), "uh": r1(n, 2),
            "ut": r1(n, 2), "uid": r1(n, 2), "acc": r1(n, 2), "spd": r1(n), "wg": r1(n),
            "ms": np.zeros(1),
        }  # fmt: skip
        t0 = time.perf_counter()
        st.run(
            self.law.c_array, self.fp, self.ip, self.k, self.k + ticks, self.goals, self.live,
            e0, e0, es, self.walk, self.walk, self.truth, self.hist, self.prof, rec,
        )  # fmt: skip
        self.k += ticks
        return time.perf_counter() - t0


def _ticks_for(n: int, quick: bool) -> int:
    steps = 2e5 if quick else 1e6  # agent-steps per timed call
    return max(5, int(steps / n))


def _tick_rate(n: int, quick: bool, threads: int) -> tuple[float, NDArray[np.int64]]:
    """Agent-steps per second (median of 3 calls) and the cycles per stage, ``threads``
    blocks of agents."""
    f = _Fleet(n, threads=threads)
    ticks = _ticks_for(n, quick)
    f.run(2)  # compile / warm
    f.prof[:] = 0
    walls = [f.run(ticks) for _ in range(3)]
    return n * ticks / float(np.median(walls)), f.prof.copy()


def run_tick_suite(quick: bool = False) -> dict[str, Any]:
    tick_rate: dict[str, float] = {}
    parallel: dict[str, float] = {}
    share: dict[str, float] = {}
    threads = tick.parallel_threads()
    for n in (48, 1000, 10000):
        rate, prof = _tick_rate(n, quick, 1)
        tick_rate[str(n)] = round(rate)
        total = float(prof.sum())
        for i, s in enumerate(tick.PROF_STAGES):
            share[f"{n}/{s}"] = round(float(prof[i]) / total, 3)
        if n >= 1000 and threads > 1:
            parallel[str(n)] = round(_tick_rate(n, quick, threads)[0])
    return {
        "batch_tick_agent_steps_per_s": tick_rate,
        "batch_tick_agent_steps_per_s_parallel": parallel,
        "batch_tick_parallel_threads": threads,
        "tick_stage_share": share,
    }


def run_scenario_suite(quick: bool = False) -> dict[str, Any]:
    seconds = 60.0 if quick else 720.0
    sc, _ = load_scenario(PAPER5, [f"duration_s={seconds}", "stop_when_reached=false"])
    run_scenario(sc, check=False)  # the first call also compiles (cached on disk)
    walls = []
    res = None
    for _ in range(1 if quick else 3):
        res = run_scenario(sc, check=False)
        walls.append(res.wall_time_s)
    assert res is not None
    wall = float(np.median(walls))
    sep = min(res.min_sep_aa_m, res.min_sep_ab_m)
    out: dict[str, Any] = {
        "scenario5_wall_s": round(wall, 3),
        "scenario5_sim_s": round(res.sim_time_s, 1),
        "scenario5_agent_steps_per_s": round(res.agent_steps / wall),
        # None: no pair came within R_c (JSON has no inf)
        "scenario5_min_separation_m": round(sep, 3) if math.isfinite(sep) else None,
    }
    with tempfile.TemporaryDirectory(prefix="fts-bench-") as tmp:
        cmd = [sys.executable, "-m", "sim_bridge.cli", "run", str(PAPER5), "--out", tmp,
               "--no-progress"]  # fmt: skip
        if quick:
            cmd += ["--set", "duration_s=60"]
        t0 = time.perf_counter()
        subprocess.run(cmd, check=True, capture_output=True, timeout=600, cwd=PAPER5.parents[2])
        out["paper5_command_wall_s"] = round(time.perf_counter() - t0, 3)
    return out
