"""The airframe's real limits, read from the autopilot's parameters, fed into the law's limits.

The paper's plant follows any acceleration up to accel_max (12 m/s^2 by default); a real
autopilot's velocity loop does not. PX4 flies OFFBOARD velocity + acceleration setpoints within
its tilt limit and its velocity controller (MPC_*); ArduCopter's GUIDED shapes them with the
waypoint navigator's speed and acceleration (WPNAV_*) inside its lean-angle limit (ANGLE_MAX). A
law that commands more than that runs ahead of the vehicle: its observer integrates the
commanded acceleration the vehicle cannot follow (issue 13: |y - r_hat| 14-29 m on ArduCopter)
and it brakes later than the vehicle can (1.5-2.3 m overshoot at PX4 arrivals).

Here, once per setup:

- ``read_limits``: the parameters below, all requested at once, each answered or not within
  ``airframe.param_s`` (a parameter the autopilot does not know is left out, never guessed);
- ``AirframeLimits``: the horizontal speed, acceleration and jerk the autopilot follows;
- ``limit_law``: the law's own limits (``LawParams``: velocity_max, speed_max, accel_max,
  udot_max) lowered to them: the same law (``guidance.law``), other parameters (A1);
- ``shaping``: the controller's service-side measures (``controller.Shaping``, A2-A5).

Param -> limit (units converted to SI):

=========  ====================================================================================
PX4        speed = MPC_XY_VEL_MAX; accel = min(MPC_ACC_HOR_MAX, g tan MPC_TILTMAX_AIR);
           approach = MPC_ACC_HOR (the auto modes' acceleration); jerk = MPC_JERK_AUTO
ArduPilot  speed = WPNAV_SPEED / 100; accel = min(WPNAV_ACCEL / 100, g tan(ANGLE_MAX / 100));
           approach = accel (GUIDED shapes with WPNAV_ACCEL already); jerk = PSC_JERK_XY
=========  ====================================================================================

No I/O of its own: the parameter protocol goes through the session's link and its ``params``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace

from ..params import LawParams
from .controller import Shaping

log = logging.getLogger(__name__)

G_MPS2 = 9.80665
PARAM_RETRY_S = 0.5  # PARAM_REQUEST_READ re-sent this often for the ones not answered yet

# A3 per autopilot: (gain L [1/s], deadband [m/s]) of the measured-velocity correction. PX4's
# OFFBOARD loop follows the acceleration feed-forward within ~0.15 s: correct all of it. ArduCopter
# shapes GUIDED targets (jerk-limited, PSC_JERK_XY): a full-gain correction closes eq. (27)'s
# finite-time tracking term around that lag and hunts at the goal (measured on SITL: +-0.7 m/s,
# +-accel_max, ~1.2 s period); half the gain and only the innovation beyond 0.4 m/s do not.
VELOCITY_LOOP = {"px4": (10.0, 0.0), "ardupilot": (5.0, 0.4)}
DEFAULT_LOOP = (10.0, 0.0)
# A6 per autopilot: the terminal zone radius [m] in which the autopilot's own velocity loop
# tracks a linear reference toward the goal (velocity only). PX4 SIH: eq. (27)'s finite-time
# tracking on the measured velocity (A3) against OFFBOARD's velocity PID settles into a limit
# cycle at the goal (the vehicle circled 0.3-0.6 m from it at 0.4-0.5 m/s, +-3 m/s^2, ~1.2 s
# period, for as long as it hovered); ArduCopter arrives within 0.2 m without it (off).
TERMINAL_M = {"px4": 2.0}

PX4_PARAMS = (
    "MPC_XY_VEL_MAX",
    "MPC_ACC_HOR",
    "MPC_ACC_HOR_MAX",
    "MPC_TILTMAX_AIR",
    "MPC_JERK_AUTO",
)
ARDUPILOT_PARAMS = ("WPNAV_SPEED", "WPNAV_ACCEL", "ANGLE_MAX", "PSC_JERK_XY")


@dataclass(frozen=True)
class AirframeOptions:
    """Config section ``airframe:`` (docs/service.md "Airframe limits")."""

    read_params: bool = True  # read the limits from the autopilot at setup
    measured_velocity: bool = True  # A3 / A5 use LOCAL_POSITION_NED's velocity; false: off
    param_s: float = 2.0  # wait this long for the parameters (all requested at once)
    accel_fraction: float = 0.9  # share of the autopilot's acceleration given to law.accel_max
    approach_fraction: float = 0.5  # share of accel_max the arrival budgets for braking (A2)
    settle_s: float = 0.0  # A2: near the goal the nominal speed ~ distance / settle_s; 0: off
    velocity_gain_per_s: float = (
        0.0  # u_hat corrected toward v_measured - w_av (A3); 0: VELOCITY_LOOP
    )
    velocity_deadband_mps: float = -1.0  # A3: the innovation below this is not; < 0: VELOCITY_LOOP
    velocity_bound_mps: float = 1.5  # |u_hat - (v_measured - w_av)| bound; 0: off (A3)
    position_bound_fraction: float = 0.5  # |y - r_hat| bound as a share of delta_e; 0: off (A4)
    jerk_mps3: float = 0.0  # engage ramp (A5); 0: the autopilot's, else accel_max / 0.5 s
    terminal_m: float = -1.0  # A6 terminal zone radius [m]; 0: off; < 0: TERMINAL_M
    terminal_gain_per_s: float = 1.0  # A6: reference speed = gain x distance to the goal
    terminal_int_per_s2: float = 0.5  # A6: integral gain in the zone's inner half; 0: off


@dataclass(frozen=True)
class AirframeLimits:
    """What the autopilot's velocity loop follows, horizontal (inf / nan: not known)."""

    autopilot: str
    speed_mps: float = math.inf
    accel_mps2: float = math.inf
    approach_mps2: float = math.inf
    jerk_mps3: float = math.nan
    params: Mapping[str, float] = field(default_factory=dict)  # what the autopilot answered


def _tilt_accel(deg: float | None) -> float:
    if deg is None or not 0.0 < deg < 90.0:
        return math.inf
    return G_MPS2 * math.tan(math.radians(deg))


def _pos(v: float | None, scale: float = 1.0) -> float:
    """A positive finite parameter, scaled; inf when absent or unusable."""
    if v is None or not math.isfinite(v) or v <= 0.0:
        return math.inf
    return v * scale


def limits_from_params(autopilot: str, p: Mapping[str, float]) -> AirframeLimits:
    """The limits from the parameters an autopilot answered (table in the module docstring)."""
    g = p.get
    if autopilot == "px4":
        accel = min(_pos(g("MPC_ACC_HOR_MAX")), _tilt_accel(g("MPC_TILTMAX_AIR")))
        jerk = _pos(g("MPC_JERK_AUTO"))
        return AirframeLimits(
            autopilot,
            speed_mps=_pos(g("MPC_XY_VEL_MAX")),
            accel_mps2=accel,
            approach_mps2=min(_pos(g("MPC_ACC_HOR")), accel),
            jerk_mps3=jerk if math.isfinite(jerk) else math.nan,
            params=dict(p),
        )
    if autopilot == "ardupilot":
        angle = g("ANGLE_MAX")
        accel = min(
            _pos(g("WPNAV_ACCEL"), 0.01), _tilt_accel(None if angle is None else angle / 100.0)
        )
        jerk = _pos(g("PSC_JERK_XY"))
        return AirframeLimits(
            autopilot,
            speed_mps=_pos(g("WPNAV_SPEED"), 0.01),
            accel_mps2=accel,
            approach_mps2=accel,
            jerk_mps3=jerk if math.isfinite(jerk) else math.nan,
            params=dict(p),
        )
    return AirframeLimits(autopilot, params=dict(p))


def read_limits(
    autopilot: str,
    request: Callable[[str], None],
    answered: Mapping[str, float],
    wait: Callable[[Callable[[], bool], float], bool],
    clock: Callable[[], float],
    timeout_s: float,
    stopped: Callable[[], bool] = lambda: False,
) -> AirframeLimits:
    """Request the autopilot's limit parameters (all at once, again every PARAM_RETRY_S for the
    ones not answered) until all came or ``timeout_s``; the limits from what came."""
    names = {"px4": PX4_PARAMS, "ardupilot": ARDUPILOT_PARAMS}.get(autopilot, ())
    deadline = clock() + timeout_s

    def missing() -> list[str]:
        return [n for n in names if n not in answered]

    while missing() and clock() < deadline and not stopped():
        for n in missing():
            request(n)
        wait(lambda: not missing(), max(0.0, min(PARAM_RETRY_S, deadline - clock())))
    got = {n: float(answered[n]) for n in names if n in answered}
    if missing():
        log.warning("%s: airframe parameters not answered within %g s: %s (the law's own "
                    "limits stand for them)", autopilot, timeout_s, ", ".join(missing()))  # fmt: skip
    return limits_from_params(autopilot, got)


def limit_law(law: LawParams, lim: AirframeLimits, opt: AirframeOptions) -> LawParams:
    """A1: the law's limits lowered to the airframe's (never raised). velocity_max bounds the
    air-relative |u_hat_id|, so the ground speed limit less |w_av| (at least half of it)."""
    accel = min(law.accel_max, opt.accel_fraction * lim.accel_mps2)
    speed = lim.speed_mps
    w = math.hypot(*law.w_av_vec)
    air = max(speed - w, 0.5 * speed)
    return replace(
        law,
        accel_max=accel,
        udot_max=min(law.udot_max, accel) if accel < law.accel_max else law.udot_max,
        velocity_max=min(law.velocity_max, air),
        speed_max=min(law.speed_max, air),
    )


def shaping(
    law: LawParams, lim: AirframeLimits, opt: AirframeOptions, configured: LawParams | None = None
) -> Shaping:
    """The controller's service-side measures for this airframe (law: after ``limit_law``;
    ``configured``: the law as configured, whose accel_max bounds a setpoint step, A3/A5)."""
    approach = min(opt.approach_fraction * law.accel_max, lim.approach_mps2)
    gain, deadband = VELOCITY_LOOP.get(lim.autopilot, DEFAULT_LOOP)
    if opt.jerk_mps3 > 0.0:
        jerk = opt.jerk_mps3
    elif math.isfinite(lim.jerk_mps3):
        jerk = lim.jerk_mps3
    else:
        jerk = law.accel_max / 0.5
    return Shaping(
        approach_mps2=approach,
        settle_s=opt.settle_s,
        velocity_bound_mps=opt.velocity_bound_mps,
        velocity_gain_per_s=opt.velocity_gain_per_s or gain,
        velocity_deadband_mps=deadband
        if opt.velocity_deadband_mps < 0.0
        else opt.velocity_deadband_mps,
        step_mps2=(configured or law).accel_max,
        position_bound_m=opt.position_bound_fraction * law.delta_e,
        jerk_mps3=jerk,
        use_velocity=opt.measured_velocity,
        terminal_m=TERMINAL_M.get(lim.autopilot, 0.0) if opt.terminal_m < 0.0 else opt.terminal_m,
        terminal_gain_per_s=opt.terminal_gain_per_s,
        terminal_int_per_s2=opt.terminal_int_per_s2,
    )


def describe(before: LawParams, after: LawParams, lim: AirframeLimits, sh: Shaping) -> str:
    """One log line: what was read and what it changed."""
    read = ", ".join(f"{k}={v:g}" for k, v in lim.params.items()) or "nothing read"
    return (
        f"airframe ({read}): speed_max {before.speed_max:g} -> {after.speed_max:g} m/s, "
        f"velocity_max {before.velocity_max:g} -> {after.velocity_max:g} m/s, accel_max "
        f"{before.accel_max:g} -> {after.accel_max:g} m/s^2; arrival braking "
        f"{sh.approach_mps2:g} m/s^2, engage jerk {sh.jerk_mps3:g} m/s^3, velocity gain "
        f"{sh.velocity_gain_per_s:g} /s beyond {sh.velocity_deadband_mps:g} m/s, bound {sh.velocity_bound_mps:g} m/s, position bound "
        f"{sh.position_bound_m:g} m, terminal zone {sh.terminal_m:g} m at "
        f"{sh.terminal_gain_per_s:g} /s"
    )
