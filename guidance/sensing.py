"""Bounded sensing-error models (the paper's eps_s, Assumption 2), shared by the batch simulator
and the service's injected error. Pure numpy with an explicit seeded generator.

Models, per observer/target pair, position and velocity independently:

- ``none``: no error.
- ``uniform``: a fresh sample, uniform over the disc of radius bound, at every draw.
- ``bias``: one sample per pair, uniform over the disc, constant for the whole run.
- ``walk``: a random walk per pair (step ``walk_step`` x bound per draw, Gaussian), projected
  back into the disc, so it wanders but never leaves it.

Every draw is clipped to the bound, so |error| <= bound holds exactly (a test checks it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

SensingModel = Literal["none", "uniform", "bias", "walk"]
SENSING_MODELS = ("none", "uniform", "bias", "walk")


def _disc(rng: np.random.Generator, shape: tuple[int, ...], radius: float) -> F64:
    """Uniform samples over a disc of the given radius: shape + (2,)."""
    u = rng.random((2, *shape))
    ang = (2.0 * np.pi) * u[0]
    rad = radius * np.sqrt(u[1])
    out = np.empty((*shape, 2))
    out[..., 0] = rad * np.cos(ang)
    out[..., 1] = rad * np.sin(ang)
    return out


@njit(cache=True)
def _disc_kernel(u_ang: F64, u_rad: F64, radius: float, out: F64) -> None:
    for i in range(u_ang.shape[0]):
        a = 2.0 * math.pi * u_ang[i]
        r = radius * math.sqrt(u_rad[i])
        out[i, 0] = r * math.cos(a)
        out[i, 1] = r * math.sin(a)


def _disc_from(u_ang: F64, u_rad: F64, radius: float) -> F64:
    """Map two uniform [0, 1) arrays to uniform samples over the disc: shape + (2,)."""
    out = np.empty((u_ang.size, 2))
    _disc_kernel(
        np.ascontiguousarray(u_ang).reshape(-1),
        np.ascontiguousarray(u_rad).reshape(-1),
        radius,
        out,
    )
    return out.reshape((*u_ang.shape, 2))


def _clip(x: F64, bound: float) -> F64:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    scale = np.where(n > bound, bound / np.maximum(n, 1e-300), 1.0)
    return np.asarray(x * scale, np.float64)


@dataclass
class SensingError:
    """Error generator for ``n_observers`` x ``n_targets`` pairs (targets may grow, see ``grow``)."""

    model: SensingModel
    pos_bound_m: float
    vel_bound_mps: float
    n_observers: int
    n_targets: int
    seed: int = 0
    walk_step: float = 0.05
    _rng: np.random.Generator = field(init=False, repr=False)
    _pos_state: F64 = field(init=False, repr=False)
    _vel_state: F64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.model not in SENSING_MODELS:
            raise ValueError(f"sensing model must be one of {SENSING_MODELS}, got {self.model!r}")
        if not (self.pos_bound_m >= 0.0 and self.vel_bound_mps >= 0.0):
            raise ValueError("sensing error bounds must be >= 0")
        self._rng = np.random.default_rng(self.seed)
        self._pos_state = np.zeros((self.n_observers, 0, 2))
        self._vel_state = np.zeros((self.n_observers, 0, 2))
        self.grow(self.n_targets)

    def grow(self, n_targets: int) -> None:
        """Make room for at least n_targets targets (new pairs get their own bias/walk state)."""
        have = self._pos_state.shape[1]
        if n_targets <= have:
            return
        extra = n_targets - have
        shape = (self.n_observers, extra)
        if self.model in ("bias", "walk"):
            p = _disc(self._rng, shape, self.pos_bound_m)
            v = _disc(self._rng, shape, self.vel_bound_mps)
        else:
            p = np.zeros((*shape, 2))
            v = np.zeros((*shape, 2))
        self._pos_state = np.concatenate([self._pos_state, p], axis=1)
        self._vel_state = np.concatenate([self._vel_state, v], axis=1)
        self.n_targets = n_targets

    def draw(self, observers: I64, targets: I64) -> tuple[F64, F64]:
        """Errors for pairs (observers[i], targets[i, k]): observers ``(N,)``, targets ``(N, K)``.

        Returns (pos_err_m, vel_err_mps), each ``(N, K, 2)``, each of norm <= its bound.
        """
        obs = np.asarray(observers, np.int64)
        tgt = np.asarray(targets, np.int64)
        if tgt.size and int(tgt.max()) >= self.n_targets:
            self.grow(int(tgt.max()) + 1)
        shape = tgt.shape
        if self.model == "none":
            return np.zeros((*shape, 2)), np.zeros((*shape, 2))
        if self.model == "uniform":
            u = self._rng.random((4, *shape))
            return _disc_from(u[0], u[1], self.pos_bound_m), _disc_from(
                u[2], u[3], self.vel_bound_mps
            )
        oi = np.broadcast_to(obs[:, None], shape)
        if self.model == "walk":
            for state, bound in (
                (self._pos_state, self.pos_bound_m),
                (self._vel_state, self.vel_bound_mps),
            ):
                cur = state[oi, tgt]
                cur = cur + self.walk_step * bound * self._rng.standard_normal(cur.shape)
                state[oi, tgt] = _clip(cur, bound)
        return (
            _clip(self._pos_state[oi, tgt], self.pos_bound_m),
            _clip(self._vel_state[oi, tgt], self.vel_bound_mps),
        )
