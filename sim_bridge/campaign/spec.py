"""Campaign specs (``config/campaigns/*.yaml``): scenario families as distributions, plus a seed.

Loaded by the project's one strict loader (``guidance.config.load_yaml`` / ``build``): unknown
or misspelt keys, wrong types, duplicate keys, anchors and aliases are errors naming the key, the
value, the rule and the file:line; ranges are checked here, on load, with the same error.

A value that is a distribution is written either as a constant (``class_a: 4``) or as a range
(``class_a: {min: 2, max: 8}``: uniform, integers inclusive); a choice is a list (``layouts:
[random, circle]``: uniform over the list; repeat an entry to weight it).

Generators (``generator``):
- ``sampled``: agents, class-B bodies, wind, sensing and law drawn from the family's
  distributions (``sim_bridge.campaign.generate``);
- ``search-random`` / ``search-lattice`` / ``search-inside``: the seeded families of
  ``sim_bridge.search`` (issue 10), as they are;
- ``scenario``: a scenario file (``base``, e.g. ``paper-1``) under perturbed parameters.

``accept``: which checks a generated scenario of an assumption family must pass
(``sim_bridge.scenario.check_assumptions``): ``paper`` (Assumptions 3 and 5), ``product``
(those and the product's conditions S3-S6, docs/safety.md) or ``any`` (none). A scenario that
fails is redrawn (up to ``max_attempts``, deterministically); the check of the scenario that runs
is recorded either way. ``breaks`` names the one assumption an adversarial family breaks on
purpose (``BREAKS``); such a family is not redrawn, and the row records whether the check saw it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal

from guidance.config import Marks, apply_overrides, build, check_schema_version, load_yaml
from guidance.errors import ConfigError
from guidance.params import LawParams, validate

from ..scenario import Scenario, load_scenario

SCENARIO_DIR = Path(__file__).resolve().parents[2] / "config" / "scenarios"

Layout = Literal["random", "circle", "crossing", "grid"]
Motion = Literal["straight", "waypoints", "circling", "swarm"]
WindKind = Literal["constant", "spatial", "spatiotemporal"]
SensingModel = Literal["none", "uniform", "bias", "walk"]
Plant = Literal["paper", "autopilot"]
Generator = Literal["sampled", "search-random", "search-lattice", "search-inside", "scenario"]
Accept = Literal["paper", "product", "any"]
Break = Literal[
    "starts",
    "goals",
    "goals_clear",
    "obstacle_spacing",
    "obstacle_speed",
    "start_distance",
    "sensing_bound",
]

# What ``check_assumptions`` calls each broken assumption (None: the check cannot see it, e.g. a
# sensing error larger than the law's eps_s is a property of the world, not of the scenario file
# the law is told about).
BREAKS: dict[str, str | None] = {
    "starts": "Assumption 3 (starts)",
    "goals": "Assumption 3 (goals)",
    "goals_clear": "Assumption 5 (goals clear)",
    "obstacle_spacing": "Assumption 5 (obstacle spacing)",
    "obstacle_speed": "Product S4",
    "start_distance": "Product S3",
    "sensing_bound": None,
}

_LAW_FLOATS = tuple(f.name for f in fields(LawParams) if f.type in ("float", float))


def law_name(key: str) -> str:
    """A law key as written (``lambda``, as in the scenario files) -> its field (``lambda_``)."""
    return f"{key}_" if f"{key}_" in _LAW_FLOATS else key


@dataclass(frozen=True)
class IntRange:
    """Uniform integer in [min, max] (both included)."""

    min: int
    max: int

    def __post_init__(self) -> None:
        if self.min > self.max:
            raise ConfigError("range", {"min": self.min, "max": self.max}, "needs min <= max")


@dataclass(frozen=True)
class FloatRange:
    """Uniform real in [min, max]."""

    min: float
    max: float

    def __post_init__(self) -> None:
        if self.min > self.max:
            raise ConfigError("range", {"min": self.min, "max": self.max}, "needs min <= max")


IntDist = int | IntRange
FloatDist = float | FloatRange


def lo_hi(d: IntDist | FloatDist) -> tuple[float, float]:
    if isinstance(d, (IntRange, FloatRange)):
        return float(d.min), float(d.max)
    return float(d), float(d)


@dataclass(frozen=True)
class ClassBDist:
    """Class-B bodies (non-cooperative, Sec. IV): how many, how they move, how fast.
    ``straight`` crosses the fleet's area on a line; ``waypoints`` loops through 3 points in it;
    ``circling`` flies a circle; ``swarm`` is a V-formation of ``swarm_size`` bodies
    ``swarm_spacing_m`` apart (Scenario 2's swarm)."""

    count: IntDist = 0
    motions: tuple[Motion, ...] = ("straight",)
    speed_mps: FloatDist = field(default_factory=lambda: FloatRange(1.0, 4.0))
    circle_radius_m: FloatDist = field(default_factory=lambda: FloatRange(60.0, 200.0))
    swarm_size: IntDist = field(default_factory=lambda: IntRange(2, 4))
    swarm_spacing_m: FloatDist = field(default_factory=lambda: FloatRange(65.0, 90.0))


@dataclass(frozen=True)
class WindDist:
    """Wind (``sim_bridge.wind``): kind, and the deviation as a fraction of the law's delta_w
    (``amplitude`` in [0, 1]: the wind never leaves Assumption 1's bound)."""

    kinds: tuple[WindKind, ...] = ("constant", "spatial", "spatiotemporal")
    amplitude: FloatDist = field(default_factory=lambda: FloatRange(0.0, 1.0))


@dataclass(frozen=True)
class SensingDist:
    """Neighbour sensing error (``guidance.sensing``): model, and its bound as a fraction of the
    law's eps_s (<= 1 keeps the paper's bound; > 1 only in a family that ``breaks:
    sensing_bound``)."""

    models: tuple[SensingModel, ...] = ("none", "uniform", "bias", "walk")
    bound_fraction: FloatDist = 1.0


@dataclass(frozen=True)
class FamilySpec:
    name: str
    weight: float = 1.0
    generator: Generator = "sampled"
    description: str = ""
    # --- sampled ---
    class_a: IntDist = field(default_factory=lambda: IntRange(2, 6))
    layouts: tuple[Layout, ...] = ("random", "circle", "crossing", "grid")
    start_margin_m: FloatDist = field(default_factory=lambda: FloatRange(1.0, 20.0))
    travel_m: FloatDist = field(default_factory=lambda: FloatRange(150.0, 400.0))
    class_b: ClassBDist = field(default_factory=ClassBDist)
    wind: WindDist = field(default_factory=WindDist)
    sensing: SensingDist = field(default_factory=SensingDist)
    plants: tuple[Plant, ...] = ("paper",)
    duration_factor: float = 2.5
    # --- scenario ---
    base: str = ""
    # --- every generator ---
    law: dict[str, FloatDist] = field(default_factory=dict)
    accept: Accept = "product"
    max_attempts: int = 20
    breaks: Break | None = None


@dataclass(frozen=True)
class CampaignSpec:
    name: str
    seed: int
    families: tuple[FamilySpec, ...]
    scenarios: int = 100
    schema_version: int = 1
    description: str = ""


@dataclass(frozen=True)
class Campaign:
    """A loaded spec: the spec, the base scenarios it names (loaded), its hash and file."""

    spec: CampaignSpec
    bases: dict[str, Scenario]
    spec_hash: str
    path: str

    def family(self, name: str) -> FamilySpec:
        return next(f for f in self.spec.families if f.name == name)


def _err(marks: Marks, key: str, value: object, rule: str) -> ConfigError:
    # the closest key that has a file:line (a range's min/max live below the key)
    k = key
    while k and k not in marks:
        k = k.rpartition(".")[0] if "." in k else ""
    return ConfigError(key, value, rule, marks.get(k) if k else None)


def _check_dist(marks: Marks, key: str, d: IntDist | FloatDist, lo: float, hi: float) -> None:
    a, b = lo_hi(d)
    if not (lo <= a and b <= hi):
        raise _err(marks, key, d, f"must lie in [{lo:g}, {hi:g}]")


def _nonempty(marks: Marks, key: str, v: tuple[Any, ...]) -> None:
    if not v:
        raise _err(marks, key, list(v), "must list at least one choice")


def _law_at(base: LawParams, law: dict[str, FloatDist], pick: int) -> LawParams:
    vals: dict[str, Any] = {law_name(k): lo_hi(v)[pick] for k, v in law.items()}
    return replace(base, **vals)


def _check_family(f: FamilySpec, key: str, marks: Marks, bases: dict[str, Scenario]) -> None:
    if not f.weight > 0.0:
        raise _err(marks, f"{key}.weight", f.weight, "must be > 0")
    if not 1 <= f.max_attempts <= 1000:
        raise _err(marks, f"{key}.max_attempts", f.max_attempts, "must lie in [1, 1000]")
    if not 2.0 <= f.duration_factor <= 20.0:
        raise _err(
            marks,
            f"{key}.duration_factor",
            f.duration_factor,
            "must lie in [2, 20]: the duration is at least twice the straight-line time at the "
            "nominal speed k_1",
        )
    _check_dist(marks, f"{key}.class_a", f.class_a, 1, 200)
    _check_dist(marks, f"{key}.start_margin_m", f.start_margin_m, 0.0, 1e4)
    _check_dist(marks, f"{key}.travel_m", f.travel_m, 0.0, 1e5)
    b = f.class_b
    _check_dist(marks, f"{key}.class_b.count", b.count, 0, 200)
    _check_dist(marks, f"{key}.class_b.speed_mps", b.speed_mps, 0.1, 100.0)
    _check_dist(marks, f"{key}.class_b.circle_radius_m", b.circle_radius_m, 1.0, 1e5)
    _check_dist(marks, f"{key}.class_b.swarm_size", b.swarm_size, 1, 100)
    _check_dist(marks, f"{key}.class_b.swarm_spacing_m", b.swarm_spacing_m, 1.0, 1e4)
    _nonempty(marks, f"{key}.class_b.motions", b.motions)
    _nonempty(marks, f"{key}.layouts", f.layouts)
    _nonempty(marks, f"{key}.plants", f.plants)
    _nonempty(marks, f"{key}.wind.kinds", f.wind.kinds)
    _nonempty(marks, f"{key}.sensing.models", f.sensing.models)
    _check_dist(marks, f"{key}.wind.amplitude", f.wind.amplitude, 0.0, 1.0)
    top = 10.0 if f.breaks == "sensing_bound" else 1.0
    _check_dist(
        marks,
        f"{key}.sensing.bound_fraction",
        f.sensing.bound_fraction,
        0.0,
        top,
    )
    if f.breaks == "sensing_bound" and lo_hi(f.sensing.bound_fraction)[0] <= 1.0:
        raise _err(
            marks,
            f"{key}.sensing.bound_fraction",
            f.sensing.bound_fraction,
            "must be > 1 (a sensing error beyond eps_s) in a family that breaks sensing_bound",
        )
    if f.breaks is not None and f.accept != "any":
        raise _err(
            marks,
            f"{key}.accept",
            f.accept,
            "must be 'any' in an adversarial family (it breaks an assumption on purpose)",
        )
    for name in f.law:
        if law_name(name) not in _LAW_FLOATS:
            raise _err(
                marks,
                f"{key}.law.{name}",
                f.law[name],
                f"unknown or non-numeric law parameter; known: {', '.join(n.rstrip('_') for n in _LAW_FLOATS)}",
            )
    if f.generator == "scenario":
        if not f.base:
            raise _err(marks, f"{key}.base", f.base, "is required with generator: scenario")
        base_law = bases[f.base].law
    else:
        if f.base:
            raise _err(marks, f"{key}.base", f.base, "is only read with generator: scenario")
        base_law = LawParams()
    for pick in (0, 1):  # both ends of every range must be a valid law
        try:
            validate(_law_at(base_law, f.law, pick), f"{key}.law")
        except ConfigError as exc:
            raise _err(marks, exc.key, exc.value, exc.rule) from None


def _resolve_base(name: str, spec_dir: Path) -> Path:
    for cand in (spec_dir / name, SCENARIO_DIR / name, SCENARIO_DIR / f"{name}.yaml"):
        if cand.is_file():
            return cand.resolve()
    raise ConfigError("base", name, f"no such scenario file (looked in {spec_dir}, {SCENARIO_DIR})")


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {f.name: _jsonable(getattr(x, f.name)) for f in fields(x)}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in sorted(x.items())}
    if isinstance(x, float) and not math.isfinite(x):
        return repr(x)
    return x


def spec_hash(spec: CampaignSpec, bases: dict[str, Scenario]) -> str:
    """sha256 (16 hex digits) of everything that decides the scenarios: the spec (without
    ``scenarios``, the count: a campaign extended to more scenarios keeps its first ones) and the
    base scenarios it reads (their content, not their path)."""
    body = {"spec": _jsonable(replace(spec, scenarios=0)), "bases": _jsonable(bases)}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def load_campaign(path: str | Path, overrides: Sequence[str] = ()) -> Campaign:
    """Load and check a campaign spec; ``overrides`` are ``--set key=value``."""
    p = Path(path)
    data, marks = load_yaml(p)
    apply_overrides(data, overrides, marks)
    check_schema_version(data, marks)
    spec = build(CampaignSpec, data, "", marks)
    if not 1 <= spec.scenarios <= 100_000_000:
        raise _err(marks, "scenarios", spec.scenarios, "must lie in [1, 1e8]")
    if not 0 <= spec.seed < 2**63:
        raise _err(marks, "seed", spec.seed, "must lie in [0, 2**63)")
    if not spec.families:
        raise _err(marks, "families", [], "a campaign needs at least one family")
    names = [f.name for f in spec.families]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _err(marks, "families", dup, "family names must be unique")
    bases: dict[str, Scenario] = {}
    for i, f in enumerate(spec.families):
        if f.generator == "scenario" and f.base and f.base not in bases:
            try:
                bases[f.base], _ = load_scenario(_resolve_base(f.base, p.parent))
            except ConfigError as exc:
                raise _err(marks, f"families[{i}].base", f.base, str(exc)) from None
        _check_family(f, f"families[{i}]", marks, bases)
    return Campaign(spec, bases, spec_hash(spec, bases), str(p))
