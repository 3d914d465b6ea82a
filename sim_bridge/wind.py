"""Wind fields w(r, t) (eq. 1, Assumption 1): constant, spatial (Fig. 3 repeated per eq. 42),
and space-and-time varying. Each checks |w - w_av| <= delta_w on a sample grid when built and
refuses with a ``WindBoundError`` naming the worst point.

Shapes: positions ``(N, 2)`` [m, fleet frame (north, east)] -> wind ``(N, 2)`` [m/s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from guidance.errors import ConfigError

F64 = NDArray[np.float64]

PERIOD_M = 200.0  # eq. (42): w(x +- 200, y +- 200, t) = w(x, y, t)


class WindBoundError(ConfigError):
    """A wind field exceeds the stated bound |w - w_av| <= delta_w."""


_KINDS = {"constant": 0, "spatial": 1, "spatiotemporal": 2}


@njit(cache=True)
def _wind_kernel(
    p: F64,
    t: float,
    kind: int,
    wx: float,
    wy: float,
    ox: float,
    oy: float,
    s: float,
    drift: float,
    omega: float,
    out: F64,
) -> None:
    for i in range(p.shape[0]):
        out[i, 0], out[i, 1] = wind_at(p[i, 0], p[i, 1], t, kind, wx, wy, ox, oy, s, drift, omega)


@njit(cache=True)
def wind_at(
    x: float, y: float, t: float, kind: int, wx: float, wy: float, ox: float, oy: float,
    s: float, drift: float, omega: float,
) -> tuple[float, float]:  # fmt: skip
    """The wind at one point (``_wind_kernel``'s per-point formula)."""
    k = math.pi / (PERIOD_M / 2.0)  # one period per 200 m (eq. 42)
    if kind == 0:
        return wx + ox, wy + oy
    if kind == 1:
        ax = k * x
        ay = k * y
        ph = 0.0
    else:
        ax = k * (x - drift * t)
        ay = k * (y + 0.5 * drift * t)
        ph = omega * t
    # (sin a cos b, cos a sin b) has norm <= 1 (sin^2 a cos^2 b + cos^2 a sin^2 b <= 1)
    return wx + s * math.sin(ax + ph) * math.cos(ay), wy + s * math.cos(ax + ph) * math.sin(ay)


@dataclass(frozen=True)
class WindField:
    """w(r, t) = w_av + delta_w * amplitude * g(r, t), with |g| <= 1 by construction.

    kind: ``constant`` (g = 0 unless ``offset`` is given), ``spatial`` (Fig. 3-like smooth field on
    [-100, 100]^2, repeated with period 200 m, eq. 42), ``spatiotemporal`` (the same pattern
    drifting and pulsing in time). ``amplitude`` in [0, 1] scales the deviation; ``offset`` is a
    constant deviation (m/s) added for the constant kind.
    """

    kind: str
    w_av: tuple[float, float]
    delta_w: float
    amplitude: float = 1.0
    offset: tuple[float, float] = (0.0, 0.0)
    omega_rad_s: float = 0.05  # time variation rate for the spatiotemporal kind
    drift_mps: float = 2.0  # pattern drift speed for the spatiotemporal kind

    def __post_init__(self) -> None:
        if self.kind not in ("constant", "spatial", "spatiotemporal"):
            raise ConfigError(
                "wind.kind", self.kind, "must be one of constant, spatial, spatiotemporal"
            )
        self.check_bound()

    def __call__(self, pos_m: F64, t_s: float) -> F64:
        p = np.ascontiguousarray(pos_m, dtype=np.float64)
        out = np.empty_like(p)
        kind = _KINDS[self.kind]
        _wind_kernel(
            p,
            float(t_s),
            kind,
            self.w_av[0],
            self.w_av[1],
            self.offset[0],
            self.offset[1],
            self.delta_w * self.amplitude,
            self.drift_mps,
            self.omega_rad_s,
            out,
        )
        return out

    def check_bound(self, samples: int = 41, times: tuple[float, ...] = (0.0, 7.3, 123.0)) -> None:
        """Sample one period (and a few times) and refuse if |w - w_av| > delta_w anywhere."""
        g = np.linspace(-PERIOD_M / 2, PERIOD_M / 2, samples)
        xx, yy = np.meshgrid(g, g)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        worst, where = 0.0, (0.0, 0.0, 0.0)
        for t in times:
            w = self(pts, t)
            dev = np.hypot(w[:, 0] - self.w_av[0], w[:, 1] - self.w_av[1])
            i = int(np.argmax(dev))
            if dev[i] > worst:
                worst, where = float(dev[i]), (float(pts[i, 0]), float(pts[i, 1]), t)
        if worst > self.delta_w * (1.0 + 1e-12):
            raise WindBoundError(
                "wind",
                f"|w - w_av| = {worst:.4f} m/s at (x, y, t) = {where}",
                f"exceeds delta_w = {self.delta_w} m/s (Assumption 1)",
            )
