"""Scenarios of a campaign: a pure function of (spec, index).

``generate(campaign, index)`` draws the family (by weight) and then the scenario from
``numpy.random.default_rng([spec.seed, index, ...])`` (PCG64: the same numbers on every machine
and numpy version that keeps its stream), so the local pool, a Dask cluster and a later replay
build the same scenario. The scenario's own seed (sensing noise) is derived from (seed, index).

The layouts (``sampled`` families; starts are ``start_distance_min_m`` (S3) + a margin apart,
goals 2.02 R_c apart, Assumption 3, unless the family breaks one):
- ``random``: starts and goals scattered in boxes (``sim_bridge.search._spread_points``), the
  goals ``travel_m`` away in a random direction;
- ``circle``: starts on a circle, each flying to the antipodal point (all meet in the centre);
- ``crossing``: two perpendicular streams crossing;
- ``grid``: a square grid of starts to a square grid of goals, rotated, shifted and permuted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np
import yaml

from guidance.errors import ConfigError
from guidance.params import LawParams
from guidance.safety import flee_speed_mps, start_distance_min_m

from ..obstacles import ObstacleSet, ObstacleSpec
from ..scenario import AgentSpec, Scenario, SensingSpec, Violation, WindSpec, check_assumptions
from ..search import _min_dist, _spread_points, make_scenario
from .spec import BREAKS, Campaign, FamilySpec, FloatRange, IntRange, law_name

T = TypeVar("T")
F64 = np.ndarray


@dataclass(frozen=True)
class Generated:
    """A campaign's scenario ``index``: its family, seed, the scenario, how many draws it took to
    pass the family's ``accept`` check, the check of the scenario that runs, and for an
    adversarial family whether the check names the assumption it breaks (None: not visible)."""

    index: int
    family: str
    seed: int
    scenario: Scenario
    attempts: int
    violations: tuple[Violation, ...]
    breaks: str | None
    break_detected: bool | None

    @property
    def paper_ok(self) -> bool:
        return not any(v.assumption.startswith("Assumption") for v in self.violations)

    @property
    def product_ok(self) -> bool:
        return not self.violations


def scenario_seed(spec_seed: int, index: int) -> int:
    """The sensing-noise seed of scenario ``index`` (31 bits, printable, replayable)."""
    return int(np.random.SeedSequence([spec_seed, index]).generate_state(1)[0]) & 0x7FFFFFFF


def family_of(c: Campaign, index: int) -> FamilySpec:
    fams = c.spec.families
    w = np.array([f.weight for f in fams], dtype=np.float64)
    u = float(np.random.default_rng([c.spec.seed, index, 0]).random())
    k = int(np.searchsorted(np.cumsum(w) / w.sum(), u, side="right"))
    return fams[min(k, len(fams) - 1)]


def _draw(rng: np.random.Generator, d: int | float | IntRange | FloatRange) -> float:
    if isinstance(d, IntRange):
        return float(rng.integers(d.min, d.max + 1))
    if isinstance(d, FloatRange):
        return float(rng.uniform(d.min, d.max))
    return float(d)


def _pick(rng: np.random.Generator, options: tuple[T, ...]) -> T:
    return options[int(rng.integers(len(options)))]


def _rot(theta: float) -> F64:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _pt(a: Any) -> tuple[float, float]:
    return (float(a[0]), float(a[1]))


def _law(rng: np.random.Generator, f: FamilySpec, base: LawParams) -> LawParams:
    vals: dict[str, Any] = {law_name(k): _draw(rng, v) for k, v in sorted(f.law.items())}
    return replace(base, **vals) if vals else base


def _layout(
    rng: np.random.Generator, layout: str, n: int, s_start: float, g_sep: float, travel: float
) -> tuple[F64, F64]:
    """(starts (n, 2), goals (n, 2)) [m], fleet frame."""
    if layout == "circle" and n >= 2:
        radius = max(s_start, g_sep) / (2.0 * math.sin(math.pi / n)) * 1.001
        radius = max(radius, travel / 2.0)
        ang = rng.uniform(0, 2 * math.pi) + 2 * math.pi * np.arange(n) / n
        starts = radius * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        return starts, -starts
    if layout == "crossing" and n >= 2:
        n1 = (n + 1) // 2
        n2 = n - n1
        sp = max(s_start, g_sep) * 1.001
        w1 = (np.arange(n1) - (n1 - 1) / 2.0) * sp
        w2 = (np.arange(n2) - (n2 - 1) / 2.0) * sp
        # the nearest start (goal) pair across the streams is sqrt(2) (half - W/2) apart
        half = max(travel / 2.0, (max(n1, n2) - 1) * sp / 2.0 + 0.75 * sp)
        starts = np.vstack(
            [np.stack([w1, np.full(n1, -half)], 1), np.stack([np.full(n2, -half), w2], 1)]
        )
        goals = np.vstack(
            [np.stack([w1, np.full(n1, half)], 1), np.stack([np.full(n2, half), w2], 1)]
        )
        rot = _rot(float(rng.uniform(0, 2 * math.pi)))
        return starts @ rot.T, goals @ rot.T
    if layout == "grid":
        k = math.ceil(math.sqrt(n))
        cells = np.array([(i % k, i // k) for i in range(n)], dtype=np.float64)
        cells -= cells.mean(axis=0)
        starts = cells * s_start @ _rot(float(rng.uniform(0, 2 * math.pi))).T
        goals = cells * g_sep * 1.001 @ _rot(float(rng.uniform(0, 2 * math.pi))).T
        goals = goals[rng.permutation(n)]
    else:  # random (and circle / crossing of a single agent)
        starts = _spread_points(rng, n, s_start, s_start * math.sqrt(n) * 2.0)
        starts -= starts.mean(axis=0)
        goals = _spread_points(rng, n, g_sep * 1.001, g_sep * math.sqrt(n) * 1.3)
        goals -= goals.mean(axis=0)
    heading = float(rng.uniform(0, 2 * math.pi))
    return starts, goals + travel * np.array([math.cos(heading), math.sin(heading)])


def _state0(spec: ObstacleSpec) -> F64:
    return ObstacleSet((spec,)).state(0.0)[0]


def _body(
    rng: np.random.Generator, motion: str, bid: str, f: FamilySpec, centre: F64, half: float
) -> tuple[ObstacleSpec, float]:
    b = f.class_b
    speed = _draw(rng, b.speed_mps)
    p = centre + rng.uniform(-half, half, 2)
    ang = float(rng.uniform(0, 2 * math.pi))
    v = speed * np.array([math.cos(ang), math.sin(ang)])
    if motion == "circling":
        spec = ObstacleSpec(
            id=bid,
            motion="circle",
            center=_pt(p),
            radius_m=_draw(rng, b.circle_radius_m),
            speed_mps=speed,
            phase_rad=float(rng.uniform(0, 2 * math.pi)),
        )
    elif motion == "waypoints":
        wps = p + rng.uniform(-half / 2, half / 2, (3, 2))
        spec = ObstacleSpec(
            id=bid, motion="waypoints", waypoints=tuple(_pt(w) for w in wps), speed_mps=speed
        )
    elif motion == "swarm":
        spec = ObstacleSpec(
            id=bid,
            motion="v_formation",
            start=_pt(p - v * float(rng.uniform(20.0, 80.0))),
            velocity=_pt(v),
            count=round(_draw(rng, b.swarm_size)),
            spacing_m=_draw(rng, b.swarm_spacing_m),
        )
    else:  # straight: crosses the point p after 10-40 s (then leaves: the run ends sooner)
        spec = ObstacleSpec(
            id=bid,
            motion="constant",
            start=_pt(p - v * float(rng.uniform(10.0, 40.0))),
            velocity=_pt(v),
        )
    return spec, speed


def _clear(spec: ObstacleSpec, speed: float, law: LawParams, starts: F64, others: F64) -> bool:
    """Starts clear of every agent (S3 for this body's speed) and > 2 d_s from the other bodies."""
    pos0 = _state0(spec)
    return bool(
        _min_dist(pos0, starts) > start_distance_min_m(law, speed) + 1.0
        and _min_dist(pos0, others) > 2.0 * law.d_s
    )


def _bodies(
    rng: np.random.Generator, f: FamilySpec, law: LawParams, starts: F64, goals: F64
) -> tuple[ObstacleSpec, ...]:
    pts = np.vstack([starts, goals])
    centre = (pts.min(axis=0) + pts.max(axis=0)) / 2.0
    half = max(float(np.ptp(pts, axis=0).max()) / 2.0, 100.0)
    out: list[ObstacleSpec] = []
    for k in range(round(_draw(rng, f.class_b.count))):
        motion = _pick(rng, f.class_b.motions)
        for _ in range(50):
            spec, speed = _body(rng, motion, f"b{k}", f, centre, half)
            others = np.vstack([_state0(o) for o in out]) if out else np.zeros((0, 2))
            if _clear(spec, speed, law, starts, others):
                out.append(spec)
                break
    return tuple(out)


def _sensing(rng: np.random.Generator, f: FamilySpec, law: LawParams) -> SensingSpec:
    model = _pick(rng, f.sensing.models)
    frac = _draw(rng, f.sensing.bound_fraction)
    if frac == 1.0:
        return SensingSpec(model=model)
    return SensingSpec(model=model, pos_bound_m=frac * law.eps_s, vel_bound_mps=frac * law.eps_s)


def _agents(starts: F64, goals: F64) -> tuple[AgentSpec, ...]:
    return tuple(
        AgentSpec(
            id=f"a{i}", start=_pt(starts[i]), goal=_pt(goals[i]), altitude_m=30.0 + 2.0 * (i % 5)
        )
        for i in range(len(starts))
    )


def _duration_s(f: FamilySpec, law: LawParams, starts: F64, goals: F64) -> float:
    """duration_factor (>= 2) times the longest straight-line time at the nominal speed k_1,
    plus a minute for the start and the hold (``sim_bridge.search._duration`` with k_1)."""
    far = float(np.hypot(*(starts - goals).T).max())
    return float(math.ceil(f.duration_factor * far / law.k_1 + 60.0))


def _sampled(rng: np.random.Generator, f: FamilySpec, name: str, seed: int) -> Scenario:
    law = _law(rng, f, LawParams())
    n = round(_draw(rng, f.class_a))
    layout = _pick(rng, f.layouts)
    s_start = start_distance_min_m(law) + _draw(rng, f.start_margin_m)
    starts, goals = _layout(rng, layout, n, s_start, 2.0 * law.R_c * 1.01, _draw(rng, f.travel_m))
    wind = WindSpec(kind=_pick(rng, f.wind.kinds), amplitude=_draw(rng, f.wind.amplitude))
    return Scenario(
        name=name,
        description=f"campaign family {f.name}, layout {layout}",
        duration_s=_duration_s(f, law, starts, goals),
        agents=_agents(starts, goals),
        plant=_pick(rng, f.plants),
        seed=seed,
        law=law,
        wind=wind,
        sensing=_sensing(rng, f, law),
        obstacles=_bodies(rng, f, law, starts, goals),
        record_rate_hz=2.0,
    )


def _from_search(rng: np.random.Generator, f: FamilySpec, name: str, seed: int) -> Scenario:
    family = f.generator.removeprefix("search-")
    sc = make_scenario(family, int(rng.integers(2**31)))
    return replace(sc, name=name, seed=seed, law=_law(rng, f, sc.law))


def _from_base(
    rng: np.random.Generator, f: FamilySpec, base: Scenario, name: str, seed: int
) -> Scenario:
    law = _law(rng, f, base.law)
    wind = replace(base.wind, kind=_pick(rng, f.wind.kinds), amplitude=_draw(rng, f.wind.amplitude))
    return replace(
        base,
        name=name,
        description=f"{base.name} perturbed (campaign family {f.name})",
        seed=seed,
        law=law,
        wind=wind,
        sensing=_sensing(rng, f, law),
        record_rate_hz=min(base.record_rate_hz, 2.0),
    )


def _with_agent(
    sc: Scenario, i: int, start: F64 | None = None, goal: F64 | None = None
) -> Scenario:
    agents = list(sc.agents)
    a = agents[i]
    agents[i] = replace(
        a,
        start=a.start if start is None else _pt(start),
        goal=a.goal if goal is None else _pt(goal),
    )
    return replace(sc, agents=tuple(agents))


def _unit(rng: np.random.Generator) -> F64:
    ang = float(rng.uniform(0, 2 * math.pi))
    return np.array([math.cos(ang), math.sin(ang)])


def apply_break(rng: np.random.Generator, sc: Scenario, what: str) -> Scenario:
    """Break one assumption (``spec.BREAKS``) of a scenario on purpose."""
    p = sc.law
    starts, goals = sc.starts(), sc.goals()
    ids = {o.id for o in sc.obstacles}
    bid = next(f"x{k}" for k in range(len(ids) + 1) if f"x{k}" not in ids)
    if what in ("starts", "goals", "start_distance") and len(sc.agents) < 2:
        raise ConfigError("breaks", what, "needs at least 2 class-A agents")
    if what == "starts":  # Assumption 3: one pair starts inside d_s
        d = float(rng.uniform(0.3, 0.95)) * p.d_s
        return _with_agent(sc, 1, start=starts[0] + d * _unit(rng))
    if what == "start_distance":  # S3: one pair between d_s and the barrier's start distance
        d = float(rng.uniform(p.d_s + 1.0, max(p.d_s + 1.0, start_distance_min_m(p) - 1.0)))
        return _with_agent(sc, 1, start=starts[0] + d * _unit(rng))
    if what == "goals":  # Assumption 3: two goals closer than 2 R_c
        d = float(rng.uniform(0.6, 1.9)) * p.R_c
        return _with_agent(sc, 1, goal=goals[0] + d * _unit(rng))
    if what == "goals_clear":  # Assumption 5: a body circles a goal inside R_c + delta_e
        body = ObstacleSpec(
            id=bid,
            motion="circle",
            center=_pt(goals[0]),
            radius_m=float(rng.uniform(0.3, 0.8)) * p.R_c,
            speed_mps=float(rng.uniform(1.0, 3.0)),
            phase_rad=float(rng.uniform(0, 2 * math.pi)),
        )
        return replace(sc, obstacles=(*sc.obstacles, body))
    mid = (starts.mean(axis=0) + goals.mean(axis=0)) / 2.0
    if what == "obstacle_spacing":  # Assumption 5: a swarm tighter than 2 d_s
        v = float(rng.uniform(2.0, 4.0)) * _unit(rng)
        t_cross = float(rng.uniform(40.0, 100.0))
        body = ObstacleSpec(
            id=bid,
            motion="v_formation",
            start=_pt(mid - v * t_cross),
            velocity=_pt(v),
            count=int(rng.integers(3, 6)),
            spacing_m=float(rng.uniform(0.4, 0.9)) * 2.0 * p.d_s,
        )
        return replace(sc, obstacles=(*sc.obstacles, body))
    if what == "obstacle_speed":  # S4: a body faster than the agents can flee
        speed = flee_speed_mps(p) - p.eps_s + float(rng.uniform(1.0, 5.0))
        v = speed * _unit(rng)
        t_cross = float(rng.uniform(30.0, 90.0))
        clear = start_distance_min_m(p, speed) + 1.0
        t_cross = max(t_cross, (clear + float(np.hypot(*(starts - mid).T).max())) / speed)
        body = ObstacleSpec(
            id=bid, motion="constant", start=_pt(mid - v * t_cross), velocity=_pt(v)
        )
        return replace(sc, obstacles=(*sc.obstacles, body))
    if what == "sensing_bound":  # the sensing error bound is drawn > 1 by the family itself
        return sc
    raise ConfigError("breaks", what, f"must be one of {', '.join(BREAKS)}")


def _passes(viol: list[Violation], accept: str) -> bool:
    if accept == "any":
        return True
    if accept == "paper":
        return not any(v.assumption.startswith("Assumption") for v in viol)
    return not viol


def generate(c: Campaign, index: int) -> Generated:
    """Scenario ``index`` of campaign ``c`` (deterministic; see the module docstring)."""
    if not 0 <= index:
        raise ConfigError("index", index, "must be >= 0")
    f = family_of(c, index)
    seed = scenario_seed(c.spec.seed, index)
    rng = np.random.default_rng([c.spec.seed, index, 1])
    name = f"{c.spec.name}-{index}"
    attempts = 0
    while True:
        attempts += 1
        if f.generator == "sampled":
            sc = _sampled(rng, f, name, seed)
        elif f.generator == "scenario":
            sc = _from_base(rng, f, c.bases[f.base], name, seed)
        else:
            sc = _from_search(rng, f, name, seed)
        if f.breaks is not None:
            sc = apply_break(rng, sc, f.breaks)
        viol = check_assumptions(sc)
        if _passes(viol, f.accept) or attempts >= f.max_attempts:
            break
    detected: bool | None = None
    if f.breaks is not None and BREAKS[f.breaks] is not None:
        tag = BREAKS[f.breaks]
        detected = any(v.assumption.startswith(str(tag)) for v in viol)
    return Generated(index, f.name, seed, sc, attempts, tuple(viol), f.breaks, detected)


# ---------------------------------------------------------------------------------------------
# Scenario YAML (replayable by ``fts-scenario run``)
# ---------------------------------------------------------------------------------------------


def _plain(x: Any) -> Any:
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def _non_default(obj: Any) -> dict[str, Any]:
    """The fields of a dataclass that differ from their defaults (a readable file)."""
    from dataclasses import MISSING, fields

    out: dict[str, Any] = {}
    for fl in fields(obj):
        v = getattr(obj, fl.name)
        if fl.default is not MISSING and v == fl.default:
            continue
        if fl.default_factory is not MISSING and v == fl.default_factory():
            continue
        out[fl.name] = v
    return out


def scenario_to_dict(sc: Scenario) -> dict[str, Any]:
    d: dict[str, Any] = {"schema_version": sc.schema_version, "name": sc.name}
    for k, v in _non_default(sc).items():
        if k in ("schema_version", "name"):
            continue
        if k == "agents":
            d[k] = [
                {
                    "id": a.id,
                    "start": list(a.start),
                    "goal": list(a.goal),
                    "altitude_m": a.altitude_m,
                }
                for a in v
            ]
        elif k == "obstacles":
            d[k] = [{"id": o.id, **_non_default(o)} for o in v]
        elif k in ("law", "wind", "sensing", "expect"):
            d[k] = _non_default(v)
        else:
            d[k] = v
    d.setdefault("duration_s", sc.duration_s)
    return _plain(d)  # type: ignore[no-any-return]


def scenario_yaml(sc: Scenario, header: str = "") -> str:
    """The scenario as YAML that ``load_scenario`` reads back equal (floats written exactly)."""
    body = yaml.safe_dump(scenario_to_dict(sc), sort_keys=False, default_flow_style=None, width=100)
    lines = "".join(f"# {h}\n" if h else "#\n" for h in header.splitlines())
    return lines + body
