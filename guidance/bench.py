"""Suite ``core`` of fts-bench (``tools/bench.py``): one vehicle's law + observer step with
K = 0, 10, 50, 200 neighbours (``vehicle_step_us``: K -> median microseconds); the law step
alone (``guidance.law._law_kernel`` in a compiled loop: no Python per step; the batch tick
calls its rows, ``_law_rows``, directly) on a fleet at 48 agents per km^2 for N = 48, 1000, 10000
(``batch_agent_steps_per_s``: N -> agent-steps per second); and the fleet step through the
Python API, neighbour search, gather and observer included, for N = 48 and 1000
(``batch_fleet_step_agent_steps_per_s``; before issue 14 this was ``batch_agent_steps_per_s``).
Core numerics only: nothing here imports the simulator, the service or the tools.

``_law_reps`` is cached on disk keyed on this file only: after a change to ``guidance/law.py``
delete ``guidance/__pycache__/bench._law_reps-*`` (or all ``*.nbi``) or it times the old law.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .law import ControlMemory, Law, Neighbours, _law_kernel, make_law, warm_up
from .neighbours import find_neighbours, gather
from .observer import ObserverState
from .params import LawParams


def _median_us(fn: Callable[[], object], min_reps: int, seconds: float) -> float:
    samples: list[int] = []
    t_end = time.perf_counter() + seconds
    while len(samples) < min_reps or time.perf_counter() < t_end:
        t0 = time.perf_counter_ns()
        fn()
        samples.append(time.perf_counter_ns() - t0)
    return float(np.median(samples)) / 1000.0


def _vehicle_case(law: Law, k: int, rng: np.random.Generator, seconds: float) -> float:
    """Median us of one vehicle's observer + law step with k neighbours inside R_c."""
    ang = rng.uniform(0, 2 * np.pi, k)
    rad = rng.uniform(30.0, 100.0, k)
    pos = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1).reshape(1, k, 2)
    nb = Neighbours(pos, rng.uniform(-5, 5, (1, k, 2)), np.ones((1, k), bool))
    goal = np.array([[500.0, 300.0]])
    y = np.zeros((1, 2))
    obs = ObserverState.start(y)
    mem = ControlMemory.initial(1)

    def step() -> None:
        nonlocal obs, mem
        obs = obs.advance(law.c_array, y, 0.02)
        out, mem = law(obs.r_hat_m, obs.u_hat_mps, obs.e_m, goal, nb, 0.02, mem)
        obs = obs.with_command(out.accel_mps2)

    return _median_us(step, 200, seconds)


def _fleet_case(law: Law, n: int, rng: np.random.Generator, seconds: float) -> float:
    """Agent-steps per second of a fleet step: neighbour search, gather, observer, law."""
    side = 1000.0 * np.sqrt(n / 48.0)  # same density: 48 agents per km^2
    pos = rng.uniform(-side / 2, side / 2, (n, 2))
    vel = rng.uniform(-5, 5, (n, 2))
    goals = rng.uniform(-side / 2, side / 2, (n, 2))
    obs = ObserverState.start(pos)
    mem = ControlMemory.initial(n)
    everyone = np.arange(n)
    radius = law.params.R_c

    def step() -> None:
        nonlocal obs, mem
        nb = gather(pos, vel, find_neighbours(pos, everyone, radius))
        obs = obs.advance(law.c_array, pos, 0.02)
        out, mem = law(obs.r_hat_m, obs.u_hat_mps, obs.e_m, goals, nb, 0.02, mem)
        obs = obs.with_command(out.accel_mps2)

    return n / (_median_us(step, 50, seconds) * 1e-6)


@njit(cache=True)
def _law_reps(
    reps: int, carr: NDArray[np.void], r: NDArray[np.float64], u: NDArray[np.float64],
    e: NDArray[np.float64], g: NDArray[np.float64], nb_p: NDArray[np.float64],
    nb_v: NDArray[np.float64], nb_m: NDArray[np.bool_], dt: float,
) -> None:  # fmt: skip
    """``reps`` law steps of the fleet, memory carried from step to step."""
    n = r.shape[0]
    up, ud = np.zeros((n, 2)), np.zeros((n, 2))
    hp = np.zeros(n, np.bool_)
    speed, nearest = np.empty(n), np.empty(n)
    d, uid, udot, a = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    flags, count = np.empty(n, np.int64), np.empty(n, np.int64)
    ok = np.empty(n, np.bool_)
    for _ in range(reps):
        _law_kernel(
            carr, r, u, e, g, nb_p, nb_v, nb_m, dt, up, ud, hp, speed, d, uid, udot, a, flags,
            nearest, count, ok,
        )  # fmt: skip
        up[:] = uid
        ud[:] = udot
        hp[:] = ok


def _law_case(law: Law, n: int, rng: np.random.Generator, seconds: float) -> float:
    """Agent-steps per second of the law step alone on a fleet at 48 agents per km^2."""
    side = 1000.0 * np.sqrt(n / 48.0)
    pos = rng.uniform(-side / 2, side / 2, (n, 2))
    vel = rng.uniform(-5, 5, (n, 2))
    goals = rng.uniform(-side / 2, side / 2, (n, 2))
    nb = gather(pos, vel, find_neighbours(pos, np.arange(n), law.params.R_c))
    u = rng.uniform(-5, 5, (n, 2))
    e = rng.uniform(-0.1, 0.1, (n, 2))
    args = (law.c_array, pos, u, e, goals, nb.pos_m, nb.vel_mps, nb.mask, 0.02)
    _law_reps(1, *args)
    reps = max(3, int(2e5 / n))
    rates: list[float] = []
    t_end = time.perf_counter() + seconds
    while len(rates) < 3 or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        _law_reps(reps, *args)
        rates.append(n * reps / (time.perf_counter() - t0))
    return float(np.median(rates))


def run_core(quick: bool = False) -> dict[str, Any]:
    law = make_law(LawParams())
    warm_up(law)
    rng = np.random.default_rng(0)
    seconds = 0.3 if quick else 1.5
    vehicle = {str(k): round(_vehicle_case(law, k, rng, seconds), 2) for k in (0, 10, 50, 200)}
    fleet = {str(n): round(_fleet_case(law, n, rng, seconds)) for n in (48, 1000)}
    step = {str(n): round(_law_case(law, n, rng, seconds)) for n in (48, 1000, 10000)}
    return {
        "vehicle_step_us": vehicle,
        "batch_agent_steps_per_s": step,
        "batch_fleet_step_agent_steps_per_s": fleet,
    }
