"""Randomized search for separation failures and non-arrivals (issue 10).

A seeded generator of batch scenarios over the families the issue names, run with the batch
simulator as a library call (``sim_bridge.batch.run_scenario``, no figures):

- ``lattice``: class-A agents on a triangular lattice just over d_s apart (the issue's dense
  starts), goals on the same lattice scaled to just over 2 R_c, rotated, shifted and permuted;
  constant-bias or other sensing, mild spatial wind.
- ``random``: 2-24 agents with starts > d_s apart in a box (a quarter of them closer than the
  product's start condition S3, docs/safety.md), goals >= 2 R_c apart, 0-6 class-B bodies
  (straight lines, circles, waypoint loops; each starting clear of S3), every wind and sensing
  model, a few law parameters varied.
- ``inside``: a lattice start with one pair placed inside d_s (outside the conditions: the law
  must still separate them and the check must say the guarantee does not apply).

Every scenario is a pure function of (family, seed): ``make_scenario(family, seed)``; the CLI
prints the seed of every run, so any line of the output is replayed by
``python -m sim_bridge.search --family F --seed S --count 1``.

    python -m sim_bridge.search --family lattice --count 12 --seed 0 [--jsonl OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal, TypeVar

import numpy as np

from guidance.params import LawParams
from guidance.safety import start_distance_min_m

from .batch import RunResult, run_scenario
from .obstacles import ObstacleSpec
from .scenario import AgentSpec, Scenario, SensingSpec, WindSpec, check_assumptions

SensingModel = Literal["none", "uniform", "bias", "walk"]
WindKind = Literal["constant", "spatial", "spatiotemporal"]
FAMILIES = ("lattice", "random", "inside")
SENSING: tuple[SensingModel, ...] = ("none", "uniform", "bias", "walk")
WINDS: tuple[WindKind, ...] = ("constant", "spatial", "spatiotemporal")
T = TypeVar("T")
NOMINAL_GROUND_SPEED_MPS = 5.0  # k_1: the law's cruise speed over ground


def triangular_lattice(n: int, spacing_m: float) -> np.ndarray:
    """The n points of a triangular lattice (spacing_m) closest to its centre: (n, 2)."""
    k = math.ceil(math.sqrt(n)) + 3
    pts = []
    for r in range(-k, k + 1):
        for c in range(-k, k + 1):
            pts.append((spacing_m * (c + 0.5 * (r % 2)), spacing_m * r * math.sqrt(3.0) / 2.0))
    a = np.array(pts)
    a -= a.mean(axis=0)
    order = np.argsort(np.hypot(a[:, 0], a[:, 1]), kind="stable")
    sel = a[order[:n]]
    return np.asarray(sel - sel.mean(axis=0), np.float64)


def _pick(rng: np.random.Generator, options: tuple[T, ...]) -> T:
    return options[int(rng.integers(len(options)))]


def _rot(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _min_dist(a: np.ndarray, b: np.ndarray) -> float:
    if len(a) == 0 or len(b) == 0:
        return math.inf
    return float(np.linalg.norm(a[:, None] - b[None], axis=-1).min())


def _spread_points(
    rng: np.random.Generator, n: int, min_sep_m: float, box_m: float, tries: int = 4000
) -> np.ndarray:
    """n points in a box of side box_m, pairwise > min_sep_m apart (rejection sampling; the box
    grows if it is too full)."""
    pts: list[np.ndarray] = []
    box = box_m
    t = 0
    while len(pts) < n:
        q = rng.uniform(-box / 2, box / 2, 2)
        if all(np.hypot(*(q - p)) > min_sep_m for p in pts):
            pts.append(q)
        t += 1
        if t > tries:
            box *= 1.25
            t = 0
    return np.array(pts)


def _duration(starts: np.ndarray, goals: np.ndarray, factor: float = 2.5) -> float:
    """At least twice the straight-line time at the nominal ground speed, plus a start-up."""
    far = float(np.hypot(*(starts - goals).T).max())
    return float(math.ceil(factor * far / NOMINAL_GROUND_SPEED_MPS + 60.0))


def _law(rng: np.random.Generator, family: str) -> LawParams:
    if family == "random":
        mu = float(rng.choice([20.0, 20.0, 50.0, 100.0]))
        accel = float(rng.choice([12.0, 12.0, 8.0]))
        return LawParams(mu=mu, accel_max=accel)
    return LawParams()


def _obstacles(
    rng: np.random.Generator,
    count: int,
    starts: np.ndarray,
    goals: np.ndarray,
    p: LawParams,
    span_m: float,
) -> tuple[ObstacleSpec, ...]:
    """class-B bodies that start > d_s from every agent; paths chosen at random (they may or may
    not keep Assumption 5: the check says which)."""
    out: list[ObstacleSpec] = []
    for k in range(count):
        kind = _pick(rng, ("constant",) * 5 + ("circle",) * 4 + ("waypoints",))
        speed = float(rng.uniform(1.0, 6.0))
        clear = start_distance_min_m(p, speed) + 1.0  # S3 for this body
        for _ in range(200):
            centre = rng.uniform(-span_m / 2, span_m / 2, 2)
            if kind == "constant":
                ang = rng.uniform(0, 2 * math.pi)
                v = speed * np.array([math.cos(ang), math.sin(ang)])
                start = centre - v * rng.uniform(30.0, 120.0)
                spec = ObstacleSpec(
                    id=f"b{k}", motion="constant", start=tuple(start), velocity=tuple(v)
                )
            elif kind == "circle":
                radius = float(rng.uniform(60.0, 250.0))
                ring = abs(np.hypot(*(goals - centre).T) - radius)
                if rng.random() < 0.8 and ring.min() < p.R_c + p.delta_e + 5.0:
                    continue  # mostly circles that keep Assumption 5 (goals clear)
                spec = ObstacleSpec(
                    id=f"b{k}",
                    motion="circle",
                    center=tuple(centre),
                    radius_m=radius,
                    speed_mps=speed,
                    phase_rad=float(rng.uniform(0, 2 * math.pi)),
                )
            else:
                wps = centre + rng.uniform(-200.0, 200.0, (3, 2))
                spec = ObstacleSpec(
                    id=f"b{k}",
                    motion="waypoints",
                    waypoints=tuple(tuple(w) for w in wps),
                    speed_mps=speed,
                )
            pos0 = _state0(spec)
            bodies = np.vstack([_state0(o) for o in out]) if out else np.zeros((0, 2))
            if _min_dist(pos0, starts) > clear and _min_dist(pos0, bodies) > 2.0 * p.d_s:
                out.append(spec)
                break
    return tuple(out)


def _state0(spec: ObstacleSpec) -> np.ndarray:
    from .obstacles import ObstacleSet

    return ObstacleSet((spec,)).state(0.0)[0]


def make_scenario(family: str, seed: int) -> Scenario:
    """The scenario of a family for a seed (deterministic)."""
    if family not in FAMILIES:
        raise ValueError(f"family must be one of {FAMILIES}, got {family!r}")
    rng = np.random.default_rng([10, FAMILIES.index(family), seed])
    p = _law(rng, family)
    if family in ("lattice", "inside"):
        n = int(rng.integers(8, 25))
        spacing = p.d_s + float(rng.uniform(1.0, 3.0))
        starts = triangular_lattice(n, spacing)
        scale = 2.0 * p.R_c * 1.01 / spacing
        theta = float(rng.uniform(0, 2 * math.pi))
        shift = rng.uniform(-300.0, 300.0, 2)
        goals = (starts * scale) @ _rot(theta).T + shift
        goals = goals[rng.permutation(n)]
        if family == "inside":
            # one pair inside d_s: move agent 1 toward agent 0
            d = starts[1] - starts[0]
            frac = float(rng.uniform(0.3, 0.9))
            starts[1] = starts[0] + d / np.linalg.norm(d) * frac * p.d_s
        sensing = SensingSpec(model=_pick(rng, ("bias", "bias", "uniform", "walk")))
        wind = WindSpec(kind="spatial", amplitude=float(rng.uniform(0.2, 1.0)))
        obstacles: tuple[ObstacleSpec, ...] = ()
    else:
        n = int(rng.integers(2, 25))
        box = float(rng.uniform(1.5, 4.0)) * p.d_s * math.sqrt(n) * 1.5
        # a quarter of the layouts denser than the product's start condition S3 (refused by
        # the check, run anyway), the rest just above it
        dense = rng.random() < 0.25
        lo = p.d_s + 1.0 if dense else start_distance_min_m(p) + 0.5
        sep = float(rng.uniform(lo, start_distance_min_m(p) if dense else lo + 15.0))
        starts = _spread_points(rng, n, sep, box)
        goals = _spread_points(rng, n, 2.0 * p.R_c * 1.001, 2.0 * p.R_c * math.sqrt(n) * 1.3)
        goals = goals + rng.uniform(-400.0, 400.0, 2)
        sensing = SensingSpec(model=_pick(rng, SENSING))
        wind = WindSpec(kind=_pick(rng, WINDS), amplitude=float(rng.uniform(0.3, 1.0)))
        span = float(max(np.ptp(np.vstack([starts, goals]), axis=0).max(), 400.0))
        obstacles = _obstacles(rng, int(rng.integers(0, 7)), starts, goals, p, span)
    agents = tuple(
        AgentSpec(
            id=f"a{i}",
            start=(float(starts[i, 0]), float(starts[i, 1])),
            goal=(float(goals[i, 0]), float(goals[i, 1])),
            altitude_m=30.0 + 2.0 * (i % 5),
        )
        for i in range(n)
    )
    return Scenario(
        name=f"{family}-{seed}",
        duration_s=_duration(starts, goals),
        agents=agents,
        seed=seed,
        law=p,
        wind=wind,
        sensing=sensing,
        obstacles=obstacles,
        record_rate_hz=2.0,
    )


@dataclass
class Outcome:
    """One run of the search, as a JSON line."""

    family: str
    seed: int
    n_agents: int
    n_obstacles: int
    sensing: str
    wind: str
    mu: float
    accel_max: float
    duration_s: float
    sim_time_s: float
    min_sep_m: float
    min_sep_aa_m: float
    min_sep_ab_m: float
    below_d_m: bool
    reached: int
    not_reached: list[str]
    max_final_error_m: float
    violations: list[str]
    accepted: bool
    guard_ticks: dict[str, int]
    wall_s: float
    stalled: int = 0  # agents stalled at the end (D21)
    stall_time_s: float = 0.0  # total stalled time over the agents (D21)

    def line(self) -> str:
        flags = ",".join(f"{k}={v}" for k, v in self.guard_ticks.items() if v)
        return (
            f"{self.family} seed={self.seed} N={self.n_agents} M={self.n_obstacles} "
            f"sensing={self.sensing} wind={self.wind} mu={self.mu:g} amax={self.accel_max:g} "
            f"min_sep={self.min_sep_m:.4g} m {'BELOW d_m ' if self.below_d_m else ''}"
            f"reached={self.reached}/{self.n_agents} T={self.sim_time_s:.0f}/{self.duration_s:.0f} s "
            f"accepted={self.accepted} violations={len(self.violations)} "
            f"stalled={self.stalled} stall_time={self.stall_time_s:.0f} s [{flags}] "
            f"({self.wall_s:.1f} s)"
        )


def outcome(
    family: str,
    seed: int,
    sc: Scenario,
    res: RunResult,
    wall_s: float,
    checked: Scenario | None = None,
) -> Outcome:
    """``checked``: the scenario the check judges (default ``sc``; the baseline judges the
    product's scenario and runs it with the paper's law)."""
    viol = [str(v) for v in check_assumptions(sc if checked is None else checked)]
    ms = min(res.min_sep_aa_m, res.min_sep_ab_m)
    ids = [a.id for a in sc.agents]
    return Outcome(
        family=family,
        seed=seed,
        n_agents=len(sc.agents),
        n_obstacles=len(res.trajectory.obstacle_ids),
        sensing=sc.sensing.model,
        wind=sc.wind.kind,
        mu=sc.law.mu,
        accel_max=sc.law.accel_max,
        duration_s=sc.duration_s,
        sim_time_s=res.sim_time_s,
        min_sep_m=ms,
        min_sep_aa_m=res.min_sep_aa_m,
        min_sep_ab_m=res.min_sep_ab_m,
        below_d_m=ms < sc.law.d_m,
        reached=int(res.reached.sum()),
        not_reached=[ids[i] for i in np.nonzero(~res.reached)[0]],
        max_final_error_m=float(res.final_goal_error_m.max()),
        violations=viol,
        accepted=not viol,
        guard_ticks=dict(res.guard_ticks),
        wall_s=wall_s,
        stalled=int(res.stalled.sum()),
        stall_time_s=float(res.stall_time_s.sum()),
    )


def run_one(family: str, seed: int, **overrides: Any) -> Outcome:
    """Generate and run one scenario; ``overrides`` replace Scenario fields (e.g. law=...)."""
    sc = make_scenario(family, seed)
    if overrides:
        sc = replace(sc, **overrides)
    t0 = time.perf_counter()
    res = run_scenario(sc)
    return outcome(family, seed, sc, res, time.perf_counter() - t0)


def paper_law(p: LawParams) -> LawParams:
    """``p`` with the product's departures off: the paper's law (D18, D19, D21 off)."""
    return replace(p, safety_filter=False, closing_deadband_mps=0.0, liveness=False)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m sim_bridge.search",
        description="Randomized search for separation failures and non-arrivals (issue 10).",
    )
    ap.add_argument("--family", choices=FAMILIES, default="random")
    ap.add_argument("--seed", type=int, default=0, help="first seed")
    ap.add_argument("--count", type=int, default=10, help="number of consecutive seeds")
    ap.add_argument("--jsonl", default=None, help="append one JSON line per run to this file")
    ap.add_argument(
        "--paper-law",
        action="store_true",
        help="run the paper's law alone (no safety filter D18, no closing deadband D19, no "
        "liveness escape D21): the "
        "baseline; the check still judges the scenario as the product would run it",
    )
    ap.add_argument(
        "--accepted-only",
        action="store_true",
        help="skip (do not run) scenarios the assumption check refuses",
    )
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    below = 0
    accepted_below = 0
    not_arrived = 0
    ran = 0
    for seed in range(args.seed, args.seed + args.count):
        checked = make_scenario(args.family, seed)
        if args.accepted_only and check_assumptions(checked):
            print(f"{args.family} seed={seed} skipped (refused by the check)", flush=True)
            continue
        sc = checked
        if args.paper_law:
            sc = replace(sc, law=paper_law(sc.law))
        t0 = time.perf_counter()
        res = run_scenario(sc)
        o = outcome(args.family, seed, sc, res, time.perf_counter() - t0, checked)
        ran += 1
        below += o.below_d_m
        accepted_below += o.below_d_m and o.accepted
        not_arrived += o.reached < o.n_agents
        print(o.line(), flush=True)
        for v in o.violations:
            print(f"    {v}", flush=True)
        if args.jsonl:
            with open(args.jsonl, "a", encoding="utf-8") as fh:
                fh.write(json.dumps(asdict(o)) + "\n")
    print(
        f"summary family={args.family} seeds={args.seed}..{args.seed + args.count - 1} "
        f"ran={ran} below_d_m={below} accepted_below_d_m={accepted_below} "
        f"runs_with_non_arrival={not_arrived}",
        flush=True,
    )
    return 1 if accepted_below else 0


if __name__ == "__main__":
    sys.exit(main())


# ---------------------------------------------------------------------------------------------
# Cause classification by ablation: rerun a scenario with one product limit removed at a time;
# the limits whose removal restores safety (or arrival) are the cause.
# ---------------------------------------------------------------------------------------------


def ablations(sc: Scenario) -> dict[str, Scenario]:
    """One variant per suspected cause, each removing exactly that departure from the proof."""
    p = sc.law
    rate = p.control_rate_hz
    return {
        "as_is": sc,
        "no_sensing_error": replace(sc, sensing=SensingSpec(model="none")),
        "no_velocity_sensing_error": replace(sc, sensing=replace(sc.sensing, vel_bound_mps=0.0)),
        "no_wind_deviation": replace(sc, wind=replace(sc.wind, amplitude=0.0)),
        "no_wind": replace(
            sc, law=replace(p, w_av=(0.0, 0.0)), wind=replace(sc.wind, amplitude=0.0)
        ),
        "no_accel_limit": replace(sc, law=replace(p, accel_max=1e4, udot_max=1e4)),
        "no_speed_limit": replace(sc, law=replace(p, speed_max=1e4, velocity_max=1e4)),
        "fast_sampling": replace(
            sc,
            law=replace(p, control_rate_hz=10 * rate),
            plant_rate_hz=sc.plant_rate_hz * 10,
        ),
        "hard_min_mu1000": replace(sc, law=replace(p, mu=1000.0)),
        "long_run_x3": replace(sc, duration_s=3 * sc.duration_s),
    }
