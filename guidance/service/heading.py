"""The heading sent in every setpoint (docs/service.md, "Heading").

The paper's law is planar (eq. 1: a double integrator in the plane); a multirotor also has a
heading, which the law leaves free. Sent with yaw ignored, each autopilot picks its own: PX4
keeps whatever yaw it had and drifts with it, ArduCopter's auto-yaw faces the direction of
travel (50-185 deg per crossing measured on real SITL, issue 13). So every setpoint carries a
yaw (type_mask 2055 / 2503, ``link.with_yaw``) from the vehicle's policy
(``vehicles[].heading``):

- ``hold`` (default): the heading the vehicle has when the service engages it (ATTITUDE.yaw);
- ``fixed``: ``fixed_deg``, turned to from the heading at engage at ``rate_dps``;
- ``velocity``: the direction of the commanded horizontal velocity when faster than
  ``min_speed_mps`` (else the last heading), at ``rate_dps``;
- ``none``: no yaw (the autopilot's own choice, the behaviour before issue 13).

Before the first engage (no reference heading) setpoints go without yaw. The heading of a
vehicle is the same angle in the fleet frame and in its LOCAL_NED (both north-aligned), so no
frame conversion is needed. Thread-safe: the compute and the streamer threads both send.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from .config import Heading
from .link import LocalSetpoint

ATTITUDE_FRESH_S = 2.0  # an ATTITUDE older than this is no heading at engage
MAX_DT_S = 0.2  # the rate limit's step never assumes a longer gap than this


def wrap_rad(a: float) -> float:
    """a in [-pi, pi)."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class HeadingKeeper:
    def __init__(self, cfg: Heading, clock: Callable[[], float] = time.monotonic) -> None:
        self.cfg = cfg
        self.clock = clock
        self._lock = threading.Lock()
        self.measured_rad = math.nan  # latest ATTITUDE.yaw
        self._measured_t = -math.inf
        self.target_rad = math.nan  # the heading sent; NaN: none (no yaw in the setpoints)
        self._last_t = -math.inf

    def on_attitude(self, yaw_rad: float) -> None:
        if math.isfinite(yaw_rad):
            with self._lock:
                self.measured_rad = yaw_rad
                self._measured_t = self.clock()

    def engage(self) -> float:
        """At engage: the reference heading (the vehicle's own, from a fresh ATTITUDE; for
        ``fixed`` the turn to fixed_deg starts there). NaN if none: setpoints go without yaw."""
        with self._lock:
            now = self.clock()
            fresh = now - self._measured_t <= ATTITUDE_FRESH_S
            if self.cfg.mode == "none":
                self.target_rad = math.nan
            elif fresh:
                self.target_rad = self.measured_rad
            elif self.cfg.mode == "fixed":
                self.target_rad = math.radians(self.cfg.fixed_deg)  # no start: turn at once
            else:
                self.target_rad = math.nan
            self._last_t = now
            return self.target_rad

    def desired_rad(self, sp: LocalSetpoint) -> float:
        """Where the policy wants the heading to be (before the rate limit)."""
        if self.cfg.mode == "fixed":
            return math.radians(self.cfg.fixed_deg)
        if self.cfg.mode == "velocity":
            vn, ve, _ = sp.vel_ned_mps
            if (
                math.isfinite(vn)
                and math.isfinite(ve)
                and math.hypot(vn, ve) >= (self.cfg.min_speed_mps)
            ):
                return math.atan2(ve, vn)
        return self.target_rad

    def yaw_for(self, sp: LocalSetpoint) -> float:
        """The heading to send with ``sp`` [rad] (NaN: none); advances the rate-limited turn."""
        with self._lock:
            if not math.isfinite(self.target_rad):
                return math.nan
            now = self.clock()
            dt = min(max(now - self._last_t, 0.0), MAX_DT_S)
            self._last_t = now
            want = self.desired_rad(sp)
            if math.isfinite(want) and want != self.target_rad:
                step = math.radians(self.cfg.rate_dps) * dt
                err = wrap_rad(want - self.target_rad)
                self.target_rad = wrap_rad(self.target_rad + max(-step, min(step, err)))
            return self.target_rad
