"""Class-B agents (dynamic obstacles, Sec. IV): bodies with bounded speed that do not cooperate.

Each motion is an exact function of time, so the batch and MAVLink simulators agree and a run is
deterministic: ``ObstacleSet.state(t) -> (pos (M, 2), vel (M, 2))`` in the fleet frame.

Motions:
- ``constant``: start + velocity t.
- ``waypoints``: piecewise-straight at ``speed_mps`` through the waypoints (looping or stopping
  at the last one).
- ``circle``: around ``center`` with ``radius_m`` at ``speed_mps`` (positive: counter-clockwise
  in (north, east) coordinates), from ``phase_rad``.
- ``v_formation`` (a swarm): ``count`` bodies in a V behind a leader that flies ``velocity``
  from ``start``; arms at ``half_angle_deg`` from the direction of travel, ``spacing_m`` apart.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from guidance.errors import ConfigError

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class ObstacleSpec:
    """One class-B body, or a swarm of them (``v_formation``). See the module docstring."""

    id: str
    motion: str = "constant"
    start: tuple[float, float] = (0.0, 0.0)
    velocity: tuple[float, float] = (0.0, 0.0)
    waypoints: tuple[tuple[float, float], ...] = ()
    speed_mps: float = 0.0
    loop: bool = True
    center: tuple[float, float] = (0.0, 0.0)
    radius_m: float = 0.0
    phase_rad: float = 0.0
    count: int = 1
    spacing_m: float = 20.0
    half_angle_deg: float = 30.0
    start_time_s: float = 0.0  # before it, the body waits at its start point

    def __post_init__(self) -> None:
        key = f"obstacles[{self.id}]"
        if self.motion not in ("constant", "waypoints", "circle", "v_formation"):
            raise ConfigError(
                f"{key}.motion", self.motion, "must be constant, waypoints, circle or v_formation"
            )
        if self.motion == "waypoints" and len(self.waypoints) < 2:
            raise ConfigError(f"{key}.waypoints", self.waypoints, "needs at least 2 points")
        if self.motion in ("waypoints", "circle") and not self.speed_mps > 0.0:
            raise ConfigError(f"{key}.speed_mps", self.speed_mps, "must be > 0")
        if self.motion == "circle" and not self.radius_m > 0.0:
            raise ConfigError(f"{key}.radius_m", self.radius_m, "must be > 0")
        if self.motion == "v_formation" and self.count < 1:
            raise ConfigError(f"{key}.count", self.count, "must be >= 1")
        for name in (
            "speed_mps",
            "radius_m",
            "spacing_m",
            "half_angle_deg",
            "phase_rad",
            "start_time_s",
        ):
            if not math.isfinite(getattr(self, name)):
                raise ConfigError(f"{key}.{name}", getattr(self, name), "must be finite")

    @property
    def n_bodies(self) -> int:
        return self.count if self.motion == "v_formation" else 1

    def body_ids(self) -> list[str]:
        if self.motion == "v_formation":
            return [f"{self.id}-{k}" for k in range(self.count)]
        return [self.id]

    def max_speed_mps(self) -> float:
        if self.motion in ("constant", "v_formation"):
            return float(math.hypot(*self.velocity))
        return float(self.speed_mps)


def _waypoints_state(spec: ObstacleSpec, t: float) -> tuple[F64, F64]:
    pts = np.asarray(spec.waypoints, dtype=np.float64)
    if spec.loop:
        pts = np.vstack([pts, pts[:1]])
    seg = np.diff(pts, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    total = float(lengths.sum())
    s = spec.speed_mps * t
    if spec.loop and total > 0.0:
        s = s % total
    elif s >= total:
        return pts[-1].copy(), np.zeros(2)
    k = 0
    while k < len(lengths) - 1 and s > lengths[k]:
        s -= lengths[k]
        k += 1
    if lengths[k] == 0.0:
        return pts[k].copy(), np.zeros(2)
    direction = seg[k] / lengths[k]
    return pts[k] + s * direction, spec.speed_mps * direction


def _v_offsets(spec: ObstacleSpec) -> F64:
    """A V formation's body offsets from its leader (count, 2): leader at index 0, then
    alternately left and right arm."""
    v = np.asarray(spec.velocity, dtype=np.float64)
    speed = math.hypot(*spec.velocity)
    fwd = v / speed if speed > 0 else np.array([1.0, 0.0])
    back = -fwd
    a = math.radians(spec.half_angle_deg)
    left = np.array(
        [
            back[0] * math.cos(a) - back[1] * math.sin(a),
            back[0] * math.sin(a) + back[1] * math.cos(a),
        ]
    )
    right = np.array(
        [
            back[0] * math.cos(-a) - back[1] * math.sin(-a),
            back[0] * math.sin(-a) + back[1] * math.cos(-a),
        ]
    )
    offsets = [np.zeros(2)]
    for k in range(1, spec.count):
        rank = (k + 1) // 2
        offsets.append((left if k % 2 else right) * spec.spacing_m * rank)
    return np.asarray(offsets)


def _spec_state(spec: ObstacleSpec, t_s: float) -> tuple[F64, F64]:
    t = max(t_s - spec.start_time_s, 0.0)
    moving = t_s >= spec.start_time_s
    start = np.asarray(spec.start, dtype=np.float64)
    v = np.asarray(spec.velocity, dtype=np.float64)
    if spec.motion == "constant":
        return (start + v * t)[None, :], (v if moving else np.zeros(2))[None, :]
    if spec.motion == "waypoints":
        p, vel = _waypoints_state(spec, t)
        return p[None, :], (vel if moving else np.zeros(2))[None, :]
    if spec.motion == "circle":
        c = np.asarray(spec.center, dtype=np.float64)
        w = spec.speed_mps / spec.radius_m
        ang = spec.phase_rad + w * t
        p = c + spec.radius_m * np.array([math.cos(ang), math.sin(ang)])
        vel = spec.speed_mps * np.array([-math.sin(ang), math.cos(ang)])
        return p[None, :], (vel if moving else np.zeros(2))[None, :]
    offsets = _v_offsets(spec)
    lead = start + v * t
    pos = lead[None, :] + offsets
    vel = np.repeat((v if moving else np.zeros(2))[None, :], spec.count, axis=0)
    return pos, vel


@dataclass(frozen=True)
class ObstacleSet:
    specs: tuple[ObstacleSpec, ...] = ()
    ids: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        ids: list[str] = []
        for s in self.specs:
            ids.extend(s.body_ids())
        if len(set(ids)) != len(ids):
            raise ConfigError("obstacles", ids, "obstacle ids must be unique")
        object.__setattr__(self, "ids", tuple(ids))

    @property
    def count(self) -> int:
        return len(self.ids)

    def max_speed_mps(self) -> float:
        return max((s.max_speed_mps() for s in self.specs), default=0.0)

    def state(self, t_s: float) -> tuple[F64, F64]:
        """(pos (M, 2) [m], vel (M, 2) [m/s]) of every class-B body at time t_s."""
        if not self.specs:
            return np.zeros((0, 2)), np.zeros((0, 2))
        parts = [_spec_state(s, t_s) for s in self.specs]
        return np.vstack([p for p, _ in parts]), np.vstack([v for _, v in parts])


def _spec_states(spec: ObstacleSpec, times_s: F64) -> tuple[F64, F64]:
    """``_spec_state`` at every time of ``times_s`` (T,): (T, bodies, 2) each, vectorised for
    the closed-form motions (the batch simulator's compiled tick takes a chunk at once)."""
    t_all = np.asarray(times_s, dtype=np.float64)
    if spec.motion == "waypoints":  # piecewise: one time at a time
        parts = [_spec_state(spec, float(t)) for t in t_all]
        return np.stack([p for p, _ in parts]), np.stack([v for _, v in parts])
    t = np.maximum(t_all - spec.start_time_s, 0.0)
    moving = (t_all >= spec.start_time_s)[:, None]
    start = np.asarray(spec.start, dtype=np.float64)
    v = np.asarray(spec.velocity, dtype=np.float64)
    if spec.motion == "constant":
        pos = start[None, :] + v[None, :] * t[:, None]
        vel = np.where(moving, v[None, :], 0.0)
        return pos[:, None, :], vel[:, None, :]
    if spec.motion == "circle":
        c = np.asarray(spec.center, dtype=np.float64)
        w = spec.speed_mps / spec.radius_m
        ang = spec.phase_rad + w * t
        cs, sn = np.cos(ang), np.sin(ang)
        pos = np.stack([c[0] + spec.radius_m * cs, c[1] + spec.radius_m * sn], axis=1)
        vel = np.where(moving, spec.speed_mps * np.stack([-sn, cs], axis=1), 0.0)
        return pos[:, None, :], vel[:, None, :]
    offsets = _v_offsets(spec)
    lead = start[None, :] + v[None, :] * t[:, None]
    pos = lead[:, None, :] + offsets[None, :, :]
    vel = np.broadcast_to(np.where(moving, v[None, :], 0.0)[:, None, :], pos.shape).copy()
    return pos, vel


def obstacle_states(obst: ObstacleSet, times_s: F64) -> tuple[F64, F64]:
    """``obst.state(t)`` for every t of ``times_s`` (T,): (pos (T, M, 2), vel (T, M, 2))."""
    times = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if not obst.specs:
        return np.zeros((times.size, 0, 2)), np.zeros((times.size, 0, 2))
    parts = [_spec_states(s, times) for s in obst.specs]
    return (
        np.ascontiguousarray(np.concatenate([p for p, _ in parts], axis=1)),
        np.ascontiguousarray(np.concatenate([v for _, v in parts], axis=1)),
    )
