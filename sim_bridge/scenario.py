"""Scenario files (``config/scenarios/*.yaml``): agents, obstacles, wind, sensing, law parameters.

Loaded strictly by ``guidance.config`` (unknown keys, wrong types: an error naming key and line).
``check_assumptions`` reports which of the paper's assumptions (docs/spec.md section 10) a scenario
violates; violations are reported, not crashes (the paper's scenarios 3 and 4 violate them on
purpose), and refused only when the caller asks for strictness.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from guidance.config import load_file, validated_law
from guidance.errors import ConfigError
from guidance.neighbours import closest_between, closest_pair
from guidance.params import LawParams
from guidance.safety import law_conditions, start_distance_min_m

from .obstacles import ObstacleSet, ObstacleSpec
from .wind import WindField


@dataclass(frozen=True)
class AgentSpec:
    """A class-A agent: start and goal in the fleet frame (north, east) [m], altitude band [m]."""

    id: str
    start: tuple[float, float]
    goal: tuple[float, float]
    altitude_m: float = 30.0


@dataclass(frozen=True)
class WindSpec:
    """Wind around the law's w_av with deviation <= delta_w (``sim_bridge.wind``)."""

    kind: Literal["constant", "spatial", "spatiotemporal"] = "constant"
    amplitude: float = 1.0
    offset: tuple[float, float] = (0.0, 0.0)
    omega_rad_s: float = 0.05
    drift_mps: float = 2.0


@dataclass(frozen=True)
class SensingSpec:
    """Neighbour sensing error (``guidance.sensing``); bounds default to the law's eps_s."""

    model: Literal["none", "uniform", "bias", "walk"] = "uniform"
    pos_bound_m: float | None = None
    vel_bound_mps: float | None = None
    walk_step: float = 0.05


@dataclass(frozen=True)
class Expectation:
    """What the paper reports for this scenario (for the README table and the tests)."""

    min_separation_at_least_d_m: bool = True
    all_reach_within_Delta_e: bool = True
    note: str = ""


@dataclass(frozen=True)
class Scenario:
    name: str
    duration_s: float
    agents: tuple[AgentSpec, ...]
    schema_version: int = 1
    description: str = ""
    plant: Literal["paper", "autopilot"] = "paper"
    plant_rate_hz: float = 100.0
    record_rate_hz: float = 10.0
    seed: int = 0
    law: LawParams = field(default_factory=LawParams)
    wind: WindSpec = field(default_factory=WindSpec)
    sensing: SensingSpec = field(default_factory=SensingSpec)
    obstacles: tuple[ObstacleSpec, ...] = ()
    reach_tolerance_m: float | None = None  # default: the law's Delta_e
    stop_when_reached: bool = True
    hold_s: float = 10.0  # "reached" means: within tolerance from some time on, and for >= hold_s
    expect: Expectation = field(default_factory=Expectation)

    def __post_init__(self) -> None:
        if not self.agents:
            raise ConfigError("agents", [], "a scenario needs at least one class-A agent")
        ids = [a.id for a in self.agents] + list(ObstacleSet(self.obstacles).ids)
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError("agents/obstacles", dup, "ids must be unique")
        for name in ("duration_s", "plant_rate_hz", "record_rate_hz"):
            if not getattr(self, name) > 0.0:
                raise ConfigError(name, getattr(self, name), "must be > 0")
        for a in self.agents:
            for v in (*a.start, *a.goal, a.altitude_m):
                if not math.isfinite(v):
                    raise ConfigError(
                        f"agents[{a.id}]", a, "start, goal and altitude_m must be finite"
                    )
        ratio = self.plant_rate_hz / self.law.control_rate_hz
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ConfigError(
                "plant_rate_hz",
                self.plant_rate_hz,
                f"must be a whole multiple of law.control_rate_hz = {self.law.control_rate_hz}",
            )

    @property
    def tolerance_m(self) -> float:
        return self.law.Delta_e if self.reach_tolerance_m is None else self.reach_tolerance_m

    def wind_field(self) -> WindField:
        w = self.wind
        return WindField(
            w.kind,
            self.law.w_av,
            self.law.delta_w,
            w.amplitude,
            w.offset,
            w.omega_rad_s,
            w.drift_mps,
        )

    def obstacle_set(self) -> ObstacleSet:
        return ObstacleSet(self.obstacles)

    def starts(self) -> np.ndarray:
        return np.array([a.start for a in self.agents], dtype=np.float64)

    def goals(self) -> np.ndarray:
        return np.array([a.goal for a in self.agents], dtype=np.float64)


def load_scenario(path: str | Path, overrides: Sequence[str] = ()) -> tuple[Scenario, list[str]]:
    """Load a scenario YAML with ``--set`` overrides; returns (scenario, warnings)."""
    sc, marks = load_file(Scenario, path, overrides)
    _, warnings = validated_law(sc.law, marks)
    sc.wind_field()  # refuses a wind that breaks its bound, naming the point
    return sc, warnings


@dataclass(frozen=True)
class Violation:
    assumption: str
    detail: str

    def __str__(self) -> str:
        return f"{self.assumption}: {self.detail}"


def _min_pair_all(points: np.ndarray, first: int | None = None) -> tuple[float, int, int]:
    """Closest pair (distance, i, j) by every pair (O(N^2): the tests' reference for
    ``_min_pair``); with ``first``, only pairs whose i < first."""
    best = (math.inf, -1, -1)
    for i, j in itertools.combinations(range(len(points)), 2):
        if first is not None and i >= first:
            continue
        d = float(np.hypot(*(points[i] - points[j])))
        if d < best[0]:
            best = (d, i, j)
    return best


def _min_pair(
    points: np.ndarray, within_m: float, first: int | None = None
) -> tuple[float, int, int]:
    """``_min_pair_all``'s answer whenever the closest pair is within ``within_m`` (the only
    case the checks report), by the cell list (``guidance.neighbours.closest_pair``)."""
    return closest_pair(points, within_m, first)


def obstacle_accel_mps2(spec: ObstacleSpec) -> float:
    """Largest acceleration of a class-B motion (inf where its velocity jumps: a waypoint corner,
    the end of a non-looping path, a delayed start)."""
    speed = spec.max_speed_mps()
    if speed == 0.0:
        return 0.0
    if spec.start_time_s > 0.0 or spec.motion == "waypoints":
        return math.inf
    if spec.motion == "circle":
        return speed * speed / spec.radius_m
    return 0.0


def check_product_conditions(sc: Scenario) -> list[Violation]:
    """The product's conditions (docs/safety.md S3-S6) the scenario breaks, each with by how much:
    start distances for the barrier at t = 0 (S3), class-B speed (S4) and acceleration (S5),
    the safety filter on (S6). S1 (Thm 5) is a law warning (``params.validate``)."""
    p = sc.law
    out: list[Violation] = []
    obst = sc.obstacle_set()
    speed = max((s.max_speed_mps() for s in sc.obstacles), default=0.0)
    accel = max((obstacle_accel_mps2(s) for s in sc.obstacles), default=0.0)
    for name, detail in law_conditions(p, speed, accel):
        if not name.startswith("S1"):
            out.append(Violation(f"Product {name}", detail))
    starts = sc.starts()
    ids = [a.id for a in sc.agents]
    need_aa = start_distance_min_m(p)
    worst: tuple[float, str, float] | None = None
    d, i, j = _min_pair(starts, need_aa)  # the closest pair is the worst one below need_aa
    if d < need_aa:
        worst = (d - need_aa, f"{ids[i]} and {ids[j]} start {d:.2f} m apart", need_aa)
    pos_b0, vel_b0 = obst.state(0.0)
    for k, bid in enumerate(obst.ids):
        need = start_distance_min_m(p, float(np.hypot(*vel_b0[k])))
        dk = np.hypot(starts[:, 0] - pos_b0[k, 0], starts[:, 1] - pos_b0[k, 1])
        short = np.where(dk < need, dk - need, np.inf)
        if not short.size:
            continue
        i = int(np.argmin(short))  # the first of the worst, as a loop over i would find
        if short[i] < np.inf and (worst is None or short[i] < worst[0]):
            d = float(dk[i])
            worst = (d - need, f"{ids[i]} and {bid} start {d:.2f} m apart", need)
    if worst is not None:
        out.append(
            Violation(
                "Product S3 (start distance)",
                f"{worst[1]} < eps_s + D_f + stopping distance = {worst[2]:.2f} m "
                f"(short by {-worst[0]:.2f} m): the barrier does not hold at t = 0, the guarantee "
                "does not apply (the filter still brakes at accel_max)",
            )
        )
    return out


def check_assumptions(sc: Scenario, sample_hz: float = 1.0) -> list[Violation]:
    """Which of Assumptions 3 and 5 (docs/spec.md section 10) and of the product's conditions
    (``check_product_conditions``, docs/safety.md) the scenario violates, with figures."""
    p = sc.law
    out: list[Violation] = []
    ids = [a.id for a in sc.agents]
    obst = sc.obstacle_set()
    pos_b0, _ = obst.state(0.0)
    starts = np.vstack([sc.starts(), pos_b0])
    all_ids = ids + list(obst.ids)
    # pairs with a class-A agent (B-B is Assumption 5)
    d, i, j = _min_pair(starts, p.d_s, first=len(ids))
    if d <= p.d_s:
        out.append(
            Violation(
                "Assumption 3 (starts)",
                f"{all_ids[i]} and {all_ids[j]} start {d:.1f} m apart <= d_s = {p.d_s}",
            )
        )
    d, i, j = _min_pair(sc.goals(), 2 * p.R_c)
    if d < 2 * p.R_c:
        where = "; Sec. V's own rule (> R_c) holds" if d > p.R_c else f"; also <= R_c = {p.R_c}"
        out.append(
            Violation(
                "Assumption 3 (goals)",
                f"goals of {ids[i]} and {ids[j]} are {d:.1f} m apart < 2 R_c = {2 * p.R_c}{where}",
            )
        )
    if obst.count:
        times = np.arange(0.0, sc.duration_s + 1e-9, 1.0 / sample_hz)
        close_pairs = 0
        near_goal_t = np.zeros(len(times), bool)
        worst_bb = math.inf
        worst_goal = math.inf
        goals = sc.goals()
        for ti, t in enumerate(times):
            pb, _ = obst.state(float(t))
            if obst.count > 1:  # the closest pair, when within 2 d_s (all that is reported)
                m = _min_pair(pb, 2 * p.d_s)[0]
                worst_bb = min(worst_bb, m)
                close_pairs += m <= 2 * p.d_s
            dg = closest_between(pb, goals, p.R_c + p.delta_e)  # likewise within R_c + delta_e
            worst_goal = min(worst_goal, dg)
            near_goal_t[ti] = dg < p.R_c + p.delta_e
        frac_bb = close_pairs / len(times)
        # "for almost all t" (Remark 5: obstacles do not *remain* near the goals): a pass over
        # a goal is transient; a violation is one that persists into the last fifth of the run.
        tail = times >= 0.8 * sc.duration_s
        frac_tail = float(np.mean(near_goal_t[tail])) if tail.any() else 0.0
        if frac_bb > 0.05:
            out.append(
                Violation(
                    "Assumption 5 (obstacle spacing)",
                    f"class-B bodies within 2 d_s = {2 * p.d_s} m of each other {100 * frac_bb:.0f}% of the time (closest {worst_bb:.1f} m)",
                )
            )
        if frac_tail > 0.05:
            out.append(
                Violation(
                    "Assumption 5 (goals clear)",
                    f"a class-B body stays within R_c + delta_e = {p.R_c + p.delta_e} m of a goal ({100 * frac_tail:.0f}% of the last fifth of the run; closest {worst_goal:.1f} m)",
                )
            )
    out.extend(check_product_conditions(sc))
    return out
