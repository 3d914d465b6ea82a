"""Parameters of the law: the paper's symbols (Sec. V) and the project's own choices.

Pure: numpy and the standard library only (no YAML, no logging). ``LawParams`` holds what a user
sets; ``derive`` computes, once, everything the paper derives from them (R_1 eq. 16, k_2 eq. 15,
the bump coefficients of eq. 5, the constant part of u_e eq. 31, the Thm 5 lower bound on d_s).
``validate`` checks every range the paper states and returns warnings for soft rules.

Units: metres, seconds, radians. Field names are the paper's symbols; each field's ``unit`` and
``rule`` metadata is the reference (``docs/parameters.md`` is generated from it by a test).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Literal, NamedTuple

from .errors import ConfigError


def _f(default: float, unit: str, doc: str) -> float:
    return field(default=default, metadata={"unit": unit, "doc": doc})


@dataclass(frozen=True)
class LawParams:
    """Every parameter of the observer and the law. Defaults are the paper's Sec. V values."""

    # --- the paper's symbols (docs/spec.md section 2) ---
    d_m: float = _f(4.0, "m", "minimum separation that must never be violated")
    eps_s: float = _f(
        5.0, "m, m/s", "bound on sensing error of a neighbour's position and velocity"
    )
    delta_e: float = _f(15.0, "m, m/s", "bound on the observer's estimation error (eq. 28)")
    d_s: float = _f(29.0, "m", "safe distance d_m + r_e + delta_e + eps_s (Thm 5)")
    R_c: float = _f(101.5, "m", "sensing radius (3.5 d_s in Sec. V)")
    Delta_e: float = _f(0.8824, "m", "bound on the final position error (Sec. V)")
    w_av: tuple[float, float] = field(
        default=(5.86, 2.96),
        metadata={"unit": "m/s", "doc": "mean wind, fleet frame (north, east)"},
    )
    delta_w: float = _f(1.92, "m/s", "max deviation of the wind from w_av (Assumption 1)")
    eps_i: float = _f(0.01, "-", "safety margin factor of eq. 41 / eq. 26, 0 < eps_i < 1")
    k_1: float = _f(5.0, "m/s", "nominal max speed k_i1 (eq. 14a)")
    k_3: float = _f(0.8538, "-", "observer gain k_i3 (eq. 18a)")
    k_4: float = _f(0.3149, "-", "observer gain k_i4 (eq. 18b)")
    alpha_r: float = _f(0.9, "-", "exponent of u_ic near the goal (eq. 14a)")
    alpha_1: float = _f(0.9, "-", "observer exponent (eq. 18a), 1/2 < alpha_1 < 1")
    alpha_2: float = _f(0.8, "-", "observer exponent (eq. 18b), = 2 alpha_1 - 1 (Lemma 3)")
    # --- the project's choices (not given by the paper; docs/decisions.md says why) ---
    d_r: float = _f(36.0, "m", "inner bump radius: sigma = 1 below it (eq. 5); >= d_s, see D3")
    mu: float = _f(20.0, "-", "soft-min sharpness (eq. 39), mu >> 1")
    lambda_: float = _f(3.0, "-", "velocity-tracking gain lambda_i (eq. 27)")
    beta_2: float = _f(0.8, "-", "velocity-tracking exponent (eq. 27), 0 < beta_2 < 1")
    speed_law: Literal["eq39", "eq24"] = field(
        default="eq39",
        metadata={"unit": "-", "doc": "eq39: obstacles (Sec. IV, default); eq24: cooperative only"},
    )
    speed_max: float = _f(12.0, "m/s", "saturation of the scalar speed s_i (D1)")
    velocity_max: float = _f(20.0, "m/s", "saturation of |u_hat_id| (D1)")
    accel_max: float = _f(12.0, "m/s^2", "saturation of |a_i| (D1)")
    udot_tau: float = _f(0.1, "s", "low-pass time constant of d/dt(u_hat_id) (D2)")
    udot_max: float = _f(10.0, "m/s^2", "bound on d/dt(u_hat_id) (D2)")
    control_rate_hz: float = _f(50.0, "Hz", "controller rate")
    den_floor: float = _f(0.05, "m", "sign-preserving floor of |r_ji . n_i| (D4)")
    field_eps: float = _f(1e-3, "-", "|F| below this counts as zero: rule (7) applies (D5)")
    goal_eps: float = _f(1e-6, "m", "|r - r_g| below this counts as at the goal (D6)")
    coincident_eps: float = _f(1e-6, "m", "|r_i - r_j| below this counts as coincident (D7)")
    u_ide0_max: float = _f(
        11.0, "m/s", "stated bound on the initial velocity error |u_ide(0)| (eq. 36)"
    )
    # --- the product's safety layer (issue 10; docs/safety.md, decisions D18-D20) ---
    safety_filter: bool = field(
        default=True,
        metadata={
            "unit": "-",
            "doc": "last-resort barrier filter on u_hat_id (D18); false: the paper's law alone",
        },
    )
    brake_fraction: float = _f(
        0.5, "-", "share of accel_max the barrier budgets for braking, 0 < f < 1 (D18)"
    )
    closing_deadband_mps: float = _f(
        5.0,
        "m/s",
        "eq. 41: sensed closing speeds up to this count as bias (ramped in from d_s to d_r, D19)",
    )
    safety_track_s: float = _f(
        0.04, "s", "velocity-error removal time when the filter acts, >= 1/control_rate_hz (D18)"
    )
    # --- liveness beyond the paper (issue 10 item 4; docs/safety.md, decision D21) ---
    liveness: bool = field(
        default=True,
        metadata={
            "unit": "-",
            "doc": "no-progress detection and escape by a rotated goal (D21); false: the "
            "goal as given",
        },
    )
    liveness_window_s: float = _f(
        30.0, "s", "no new best distance to the goal for this long (not blocked): stalled (D21)"
    )
    liveness_progress_m: float = _f(
        5.0, "m", "a new best is this much closer to the goal; no detection within it (D21)"
    )
    liveness_escape_s: float = _f(
        20.0, "s", "length of the first escape (each further one doubles, up to 8 x) (D21)"
    )
    liveness_escape_rad: float = _f(
        1.2, "rad", "rotation of the goal direction while escaping, 0 < x < pi/2 (D21)"
    )
    liveness_rest_mps: float = _f(
        7.0, "m/s", "a neighbour sensed this slow counts as resting (eps_s + delta_w) (D21)"
    )
    liveness_block_m: float = _f(
        36.0, "m", "a resting neighbour this close to the goal blocks it: no stall (D21)"
    )

    @property
    def w_av_vec(self) -> tuple[float, float]:
        return (float(self.w_av[0]), float(self.w_av[1]))


class Derived(NamedTuple):
    """Quantities the paper derives from ``LawParams``; computed once by ``derive``."""

    R_1: float  # eq. (16)
    k_2: float  # eq. (15)
    bump_a: float  # eq. (5) coefficients a, b, c, d (d renamed bump_d)
    bump_b: float
    bump_c: float
    bump_d: float
    u_e_const: float  # eq. (31) without the eps_s |u_js| / d_s term
    r_e: float  # eq. (36) from the stated bound u_ide0_max
    d_s_lower: float  # Thm 5: d_m + r_e + delta_e + eps_s
    D_f: float  # safety filter's floor on the estimated distance: d_m + eps_s + delta_e (D18)


def solve_R1(alpha_r: float) -> float:
    """Unique positive root of 1 - tanh(R)^2 = alpha_r tanh(R)/R (eq. 16), by bisection.

    g(R) = R (1 - tanh^2 R) - alpha_r tanh R is > 0 near 0 (g ~ (1 - alpha_r) R) and < 0 for large
    R, with one sign change for 0 < alpha_r < 1.
    """
    if not 0.0 < alpha_r < 1.0:
        raise ConfigError("law.alpha_r", alpha_r, "must satisfy 0 < alpha_r < 1 (eq. 16)")

    def g(r: float) -> float:
        t = math.tanh(r)
        return r * (1.0 - t * t) - alpha_r * t

    lo, hi = 1e-12, 1.0
    while g(hi) > 0.0:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if g(mid) > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def bump_coefficients(d_r: float, R_c: float) -> tuple[float, float, float, float]:
    """The coefficients a, b, c, d of eq. (5), exactly as printed."""
    q = (d_r - R_c) ** 3
    a = -2.0 / q
    b = 3.0 * (d_r + R_c) / q
    c = -6.0 * d_r * R_c / q
    d = R_c**2 * (3.0 * d_r - R_c) / q
    return a, b, c, d


def transient_overshoot(u_ide0: float, lambda_: float, beta_2: float) -> float:
    """r_e of eq. (36): |u_ide(0)|^(2 - beta_2) / (lambda (2 - beta_2))."""
    return float(u_ide0 ** (2.0 - beta_2) / (lambda_ * (2.0 - beta_2)))


def derive(p: LawParams) -> Derived:
    R_1 = solve_R1(p.alpha_r)
    k_2 = p.k_1 * math.tanh(R_1) / R_1**p.alpha_r
    a, b, c, d = bump_coefficients(p.d_r, p.R_c)
    u_e_const = (p.d_s + p.eps_s) * (p.delta_e + p.eps_s) / p.d_s
    r_e = transient_overshoot(p.u_ide0_max, p.lambda_, p.beta_2)
    return Derived(
        R_1=R_1,
        k_2=k_2,
        bump_a=a,
        bump_b=b,
        bump_c=c,
        bump_d=d,
        u_e_const=u_e_const,
        r_e=r_e,
        d_s_lower=p.d_m + r_e + p.delta_e + p.eps_s,
        D_f=p.d_m + p.eps_s + p.delta_e,
    )


def _finite(key: str, v: float) -> None:
    if not math.isfinite(v):
        raise ConfigError(key, v, "must be a finite number")


def validate(p: LawParams, prefix: str = "law") -> list[str]:
    """Raise ``ConfigError`` on a broken hard rule; return the soft-rule warnings as text."""

    def k(name: str) -> str:
        return f"{prefix}.{name}"

    for f in fields(p):
        v = getattr(p, f.name)
        if isinstance(v, float):
            _finite(k(f.name), v)
    if len(p.w_av) != 2:
        raise ConfigError(k("w_av"), p.w_av, "must be a 2-vector [north, east]")
    for x in p.w_av:
        _finite(k("w_av"), x)

    def positive(name: str) -> None:
        if not getattr(p, name) > 0.0:
            raise ConfigError(k(name), getattr(p, name), "must be > 0")

    def non_negative(name: str) -> None:
        if not getattr(p, name) >= 0.0:
            raise ConfigError(k(name), getattr(p, name), "must be >= 0")

    def open_unit(name: str, lo: float = 0.0) -> None:
        v = getattr(p, name)
        if not lo < v < 1.0:
            raise ConfigError(k(name), v, f"must satisfy {lo:g} < {name} < 1")

    for name in (
        "d_m",
        "k_1",
        "k_3",
        "k_4",
        "mu",
        "lambda_",
        "speed_max",
        "velocity_max",
        "accel_max",
        "udot_tau",
        "udot_max",
        "control_rate_hz",
        "den_floor",
        "field_eps",
        "goal_eps",
        "coincident_eps",
        "safety_track_s",
        "liveness_window_s",
        "liveness_progress_m",
        "liveness_escape_s",
    ):
        positive(name)
    for name in ("liveness_rest_mps", "liveness_block_m"):
        non_negative(name)
    if not 0.0 < p.liveness_escape_rad < math.pi / 2:
        raise ConfigError(
            k("liveness_escape_rad"),
            p.liveness_escape_rad,
            "must satisfy 0 < liveness_escape_rad < pi/2 (the escape still closes on the goal, D21)",
        )
    for name in ("eps_s", "delta_e", "Delta_e", "delta_w", "u_ide0_max", "closing_deadband_mps"):
        non_negative(name)
    open_unit("alpha_r")
    open_unit("alpha_1", 0.5)
    open_unit("alpha_2")
    open_unit("eps_i")
    open_unit("beta_2")
    open_unit("brake_fraction")
    if not p.d_s > p.d_m:
        raise ConfigError(k("d_s"), p.d_s, f"must be > d_m = {p.d_m} (Thm 5)")
    if not p.d_m < p.d_r < p.R_c:
        raise ConfigError(
            k("d_r"), p.d_r, f"must satisfy d_m = {p.d_m} < d_r < R_c = {p.R_c} (eq. 5)"
        )
    if not p.R_c > 2.0 * p.d_s:
        raise ConfigError(k("R_c"), p.R_c, f"must be > 2 d_s = {2 * p.d_s} (Assumption 3)")
    if not p.safety_track_s >= 1.0 / p.control_rate_hz - 1e-12:
        raise ConfigError(
            k("safety_track_s"),
            p.safety_track_s,
            f"must be >= one control period 1/control_rate_hz = {1.0 / p.control_rate_hz:g} s (D18)",
        )
    if p.speed_law not in ("eq39", "eq24"):
        raise ConfigError(k("speed_law"), p.speed_law, "must be 'eq39' or 'eq24'")

    warnings: list[str] = []
    if abs(p.alpha_2 - (2.0 * p.alpha_1 - 1.0)) > 1e-9:
        warnings.append(
            f"{k('alpha_2')} = {p.alpha_2} is not 2 alpha_1 - 1 = {2 * p.alpha_1 - 1:g}: "
            "the observer error dynamics are then not homogeneous (Lemma 3), finite-time "
            "convergence is not proven"
        )
    if p.mu < 5.0:
        warnings.append(f"{k('mu')} = {p.mu}: the soft-min wants mu >> 1 (eq. 39)")
    if p.d_r < p.d_s:
        warnings.append(
            f"{k('d_r')} = {p.d_r} < d_s = {p.d_s}: inside d_s the field is then not purely "
            "repulsive and r_ji . n_i can vanish (decision D3)"
        )
    if p.speed_max < p.k_1:
        warnings.append(
            f"{k('speed_max')} = {p.speed_max} < k_1 = {p.k_1}: the nominal speed is clipped"
        )
    if not p.safety_filter:
        warnings.append(
            f"{k('safety_filter')} = false: the paper's law alone does not keep d_m with the "
            "product's sampling, limits and biased sensing (condition S6, docs/safety.md)"
        )
    d = derive(p)
    if p.d_s < d.d_s_lower - 1e-9:
        warnings.append(
            f"{k('d_s')} = {p.d_s} is below the Thm 5 bound d_m + r_e + delta_e + eps_s = "
            f"{p.d_m:g} + {d.r_e:.3f} + {p.delta_e:g} + {p.eps_s:g} = {d.d_s_lower:.3f} "
            f"(r_e from eq. 36 with |u_ide(0)| <= {p.u_ide0_max:g} m/s)"
        )
    return warnings


def parameters_markdown() -> str:
    """The parameter reference (docs/parameters.md), generated from the field metadata."""
    rows = [
        "# Parameters (`law:` section)",
        "",
        "Generated from `guidance.params.LawParams` (a test keeps it in sync). Defaults are the",
        "paper's Sec. V values and the project's choices (docs/decisions.md). In YAML write",
        "`lambda` for `lambda_`.",
        "",
        "| key | default | unit | meaning |",
        "|---|---|---|---|",
    ]
    for f in fields(LawParams):
        key = f.name.rstrip("_") if f.name.endswith("_") else f.name
        rows.append(f"| `{key}` | `{f.default}` | {f.metadata['unit']} | {f.metadata['doc']} |")
    d = derive(LawParams())
    rows += [
        "",
        "Derived once (`guidance.params.derive`) from the defaults:",
        "",
        f"- R_1 = {d.R_1:.5f} m (eq. 16), k_2 = {d.k_2:.4f} (eq. 15)",
        f"- bump coefficients (eq. 5): a = {d.bump_a:.6g}, b = {d.bump_b:.6g}, c = {d.bump_c:.6g}, d = {d.bump_d:.6g}",
        f"- u_e = {d.u_e_const:.4f} + eps_s |u_js| / d_s (eq. 31)",
        f"- r_e = {d.r_e:.3f} m (eq. 36), Thm 5 bound d_m + r_e + delta_e + eps_s = {d.d_s_lower:.3f} m",
        "",
    ]
    return "\n".join(rows)
