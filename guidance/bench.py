"""Suite ``core`` of fts-bench (``tools/bench.py``): one vehicle's law + observer step with
K = 0, 10, 50, 200 neighbours (``vehicle_step_us``: K -> median microseconds) and a fleet step,
neighbour search included, for N = 48 and N = 1000 agents (``batch_agent_steps_per_s``: N ->
figure). Core numerics only: nothing here imports the simulator, the service or the tools.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .law import ControlMemory, Law, Neighbours, make_law, warm_up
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


def run_core(quick: bool = False) -> dict[str, Any]:
    law = make_law(LawParams())
    warm_up(law)
    rng = np.random.default_rng(0)
    seconds = 0.3 if quick else 1.5
    vehicle = {str(k): round(_vehicle_case(law, k, rng, seconds), 2) for k in (0, 10, 50, 200)}
    batch = {str(n): round(_fleet_case(law, n, rng, seconds)) for n in (48, 1000)}
    return {"vehicle_step_us": vehicle, "batch_agent_steps_per_s": batch}
