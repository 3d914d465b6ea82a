"""Vehicle plants, shared by the batch simulator and the MAVLink simulator (one copy).

``paper``: eq. (1) exactly: r' = u + w(r, t), u' = a. The commanded acceleration is integrated,
the wind is added to the position rate. The velocity setpoint is not used.

``autopilot``: what PX4/ArduPilot do with SET_POSITION_TARGET_LOCAL_NED velocity + acceleration:
the ground velocity v tracks v_sp with a first-order lag tau and acceleration feed-forward, and the
autopilot rejects the wind up to a bounded residual: r' = v + residual, with
|residual| <= residual_max (the residual is (w - w_av) scaled into that bound).

State arrays: ``pos_m`` (N, 2) true position, ``vel_mps`` (N, 2): for ``paper`` the air-relative u
of eq. (1); for ``autopilot`` the tracked ground velocity. ``ground_velocity`` is what a GPS sees.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

PlantKind = Literal["paper", "autopilot"]


@dataclass
class Plant:
    kind: PlantKind
    pos_m: F64
    vel_mps: F64
    tau_s: float = 0.3  # autopilot velocity-loop time constant
    residual_max_mps: float = 0.3  # autopilot wind-rejection residual bound
    delta_w_mps: float = 1.92  # wind deviation bound, to scale the residual
    w_av_mps: tuple[float, float] = (0.0, 0.0)
    _last_wind: F64 = field(default_factory=lambda: np.zeros((0, 2)))

    def __post_init__(self) -> None:
        if self.kind not in ("paper", "autopilot"):
            raise ValueError(f"plant kind must be 'paper' or 'autopilot', got {self.kind!r}")
        self.pos_m = np.array(self.pos_m, dtype=np.float64)
        self.vel_mps = np.array(self.vel_mps, dtype=np.float64)
        self._last_wind = np.zeros_like(self.pos_m)

    def position_rate(self, wind_mps: F64) -> F64:
        if self.kind == "paper":
            return np.asarray(self.vel_mps + wind_mps, np.float64)  # eq. (1): r' = u + w
        dev = wind_mps - np.asarray(self.w_av_mps)
        scale = self.residual_max_mps / max(self.delta_w_mps, 1e-9)
        return np.asarray(self.vel_mps + scale * dev, np.float64)

    def ground_velocity(self) -> F64:
        return self.position_rate(self._last_wind)

    def step(self, vel_sp_mps: F64, accel_mps2: F64, wind_mps: F64, dt_s: float) -> None:
        """Advance dt_s with the command held (zero-order hold) and the given wind (N, 2)."""
        self._last_wind = np.asarray(wind_mps, dtype=np.float64)
        rate = self.position_rate(self._last_wind)
        if self.kind == "paper":
            # eq. (1): position with the current u and w, then u' = a (explicit Euler on both,
            # the exact update for a constant a over dt is r += dt (u + w) + dt^2 a / 2).
            self.pos_m = self.pos_m + dt_s * rate + 0.5 * dt_s * dt_s * accel_mps2
            self.vel_mps = self.vel_mps + dt_s * accel_mps2
        else:
            # v' = (v_sp - v)/tau + a_ff, integrated exactly for the lag part.
            alpha = 1.0 - np.exp(-dt_s / self.tau_s)
            target = vel_sp_mps + self.tau_s * accel_mps2
            self.pos_m = self.pos_m + dt_s * rate
            self.vel_mps = self.vel_mps + alpha * (target - self.vel_mps)
