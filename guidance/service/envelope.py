"""The setpoint envelope: the last stage before the MAVLink write, which nothing bypasses.

Whatever the law, the observer or a bug computes (a spoofed LOCAL_POSITION_NED can drive the
finite-time observer's u_hat to thousands of m/s), the setpoint that leaves the process is
inside these limits:

- any non-finite component -> the brake setpoint (``link.BRAKE``: zero velocity, velocity only);
- horizontal speed |(vn, ve)| <= ``speed_mps`` (scaled, direction kept);
- horizontal acceleration feed-forward |(an, ae)| <= ``accel_mps2`` (scaled);
- vertical: |vd| <= ``vz_mps``, no vertical acceleration feed-forward (the service never sends
  one), and outside the altitude band (``down_target_m`` +- ``band_m``, fleet frame) never a
  vertical velocity that takes the vehicle further out of it.

``clamp`` is pure (no I/O, clocks or state): it returns the setpoint sent and the names of the
clamps that acted (``CLAMPS``), which the streamer counts (``envelope.<name>``) and the status
shows. Docs: docs/service.md, "Setpoint envelope".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .link import BRAKE, LocalSetpoint

CLAMPS = ("nonfinite", "speed", "accel", "vertical_speed", "vertical_accel", "band")

# A scaled vector must come out <= its bound despite rounding: scale to this fraction of it.
_SHRINK = 1.0 - 1e-12


@dataclass(frozen=True)
class Limits:
    """The envelope's bounds. ``down_target_m``: the altitude band's centre (down, fleet frame);
    the vertical velocity is the same vector in the vehicle's LOCAL_NED."""

    speed_mps: float  # horizontal speed bound
    accel_mps2: float  # horizontal acceleration feed-forward bound
    vz_mps: float  # vertical speed bound
    down_target_m: float  # altitude band centre [m, down, fleet frame]
    band_m: float  # half-width of the altitude band [m]

    def __post_init__(self) -> None:
        for name in ("speed_mps", "accel_mps2", "vz_mps", "band_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"envelope {name} = {v!r} must be finite and >= 0")
        if not math.isfinite(self.down_target_m):
            raise ValueError(f"envelope down_target_m = {self.down_target_m!r} must be finite")


def _limit2(x: float, y: float, bound: float) -> tuple[float, float, bool]:
    """(x, y) scaled down to norm <= bound (direction kept); True if it was scaled."""
    m = max(abs(x), abs(y))
    if m == 0.0:
        return x, y, False
    xs, ys = x / m, y / m  # no overflow in the norm for huge components
    n = math.hypot(xs, ys) * m
    if n <= bound:
        return x, y, False
    f = bound / math.hypot(xs, ys) * _SHRINK
    return xs * f, ys * f, True


def clamp(
    sp: LocalSetpoint, down_m: float | None, lim: Limits
) -> tuple[LocalSetpoint, tuple[str, ...]]:
    """The setpoint within ``lim`` and the clamps that acted (empty: sent as computed).
    ``down_m``: the latest measured down [m, fleet frame], None or non-finite if unknown (then
    only the vertical speed bound applies)."""
    if not sp.finite():
        return BRAKE, ("nonfinite",)
    acted: list[str] = []
    vn, ve, vd = sp.vel_ned_mps
    an, ae, ad = sp.acc_ned_mps2
    vn, ve, hit = _limit2(vn, ve, lim.speed_mps)
    if hit:
        acted.append("speed")
    an, ae, hit = _limit2(an, ae, lim.accel_mps2)
    if hit:
        acted.append("accel")
    if ad != 0.0:
        ad = 0.0
        acted.append("vertical_accel")
    if abs(vd) > lim.vz_mps:
        vd = math.copysign(lim.vz_mps, vd)
        acted.append("vertical_speed")
    if down_m is not None and math.isfinite(down_m):
        off = down_m - lim.down_target_m  # > 0: below the band's centre
        if (off > lim.band_m and vd > 0.0) or (off < -lim.band_m and vd < 0.0):
            vd = 0.0  # outside the band: never further out
            acted.append("band")
    if not acted:
        return sp, ()
    return LocalSetpoint((vn, ve, vd), (an, ae, ad), sp.type_mask), tuple(acted)
