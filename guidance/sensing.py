"""Bounded sensing-error models (the paper's eps_s, Assumption 2), shared by the batch simulator
(its Python reference path and its compiled tick) and the service's injected error.

Every random number comes from one counter-based generator, ``hash_uniform(seed, stream, tick,
observer, target, counter)``: a SplitMix64 hash of the key, no state. The same draw is thus one
function of (seed, tick, observer, target) from Python and from numba (``sim_bridge.tick`` calls
``disc_sample`` and ``walk_update`` from its kernel), independent of which other pairs were drawn,
in which order, or how many padded slots there were. Samples in the disc are by rejection from the
square (no trigonometry), Gaussian walk steps by Marsaglia's polar method (no trigonometry).

Models, per observer/target pair, position and velocity independently:

- ``none``: no error.
- ``uniform``: a fresh sample, uniform over the disc of radius bound, at every draw (tick).
- ``bias``: one sample per pair, uniform over the disc, constant for the whole run.
- ``walk``: a random walk per pair (Gaussian step, standard deviation ``walk_step`` x bound per
  draw), started from the bias sample and projected back into the disc, so it wanders but never
  leaves it. The only model with state (one (N, targets, 2) array per stream).

Every walk draw is clipped to the bound; uniform and bias samples lie inside the disc by
construction, so |error| <= bound holds (a test checks it).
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
B1 = NDArray[np.bool_]

SensingModel = Literal["none", "uniform", "bias", "walk"]
SENSING_MODELS = ("none", "uniform", "bias", "walk")
MODEL_CODES = {"none": 0, "uniform": 1, "bias": 2, "walk": 3}  # what the compiled tick takes

STREAM_POS = 0  # position error
STREAM_VEL = 1  # velocity error
BIAS_TICK = -1  # the tick key of the bias (and the walk's start) samples

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_S30 = np.uint64(30)
_S27 = np.uint64(27)
_S31 = np.uint64(31)
_S11 = np.uint64(11)
_INV53 = 1.0 / 9007199254740992.0  # 2**-53


@njit(cache=True)
def _mix(z: np.uint64) -> np.uint64:
    """SplitMix64's finaliser: a bijective avalanche of 64 bits."""
    z = (z ^ (z >> _S30)) * _M1
    z = (z ^ (z >> _S27)) * _M2
    return z ^ (z >> _S31)


@njit(cache=True)
def hash_key(seed: int, stream: int, tick: int, observer: int, target: int) -> np.uint64:
    """The 64-bit hash of a key (seed, stream, tick, observer, target), each int taken modulo
    2**64: a SplitMix64 chain over the words."""
    return key_of(key_prefix(seed, stream, tick, observer), target)


@njit(cache=True)
def key_prefix(seed: int, stream: int, tick: int, observer: int) -> np.uint64:
    """The chain of ``hash_key`` up to the target: the same for every target of one
    observer at one tick, so a caller drawing for many targets hashes it once."""
    h = _mix(np.uint64(seed) + _GOLDEN)
    h = _mix(h ^ np.uint64(stream))
    h = _mix(h ^ np.uint64(tick))
    return _mix(h ^ np.uint64(observer))


@njit(cache=True)
def key_of(prefix: np.uint64, target: int) -> np.uint64:
    """``hash_key`` from its ``key_prefix``: the last word of the chain."""
    return _mix(prefix ^ np.uint64(target))


@njit(cache=True)
def key_uniform(key: np.uint64, n: int) -> float:
    """The n-th uniform number in [0, 1) of a hashed key: 53 bits of mix(key + n golden)."""
    return float(_mix(key + np.uint64(n) * _GOLDEN) >> _S11) * _INV53


@njit(cache=True)
def hash_uniform(seed: int, stream: int, tick: int, observer: int, target: int, n: int) -> float:
    """The n-th uniform number in [0, 1) of key (seed, stream, tick, observer, target)."""
    return key_uniform(hash_key(seed, stream, tick, observer, target), n)


@njit(cache=True)
def disc_sample(
    seed: int, stream: int, tick: int, observer: int, target: int, radius: float
) -> tuple[float, float]:
    """Uniform over the disc of the given radius, by rejection from the square [-1, 1)^2
    (acceptance pi/4; no trigonometry). Deterministic in the key."""
    return disc_of_key(hash_key(seed, stream, tick, observer, target), radius)


@njit(cache=True)
def disc_of_key(key: np.uint64, radius: float) -> tuple[float, float]:
    """``disc_sample`` from its hashed key (``hash_key``, or ``key_of`` a ``key_prefix``)."""
    n = 0
    while True:
        x = 2.0 * key_uniform(key, n) - 1.0
        y = 2.0 * key_uniform(key, n + 1) - 1.0
        n += 2
        if x * x + y * y < 1.0:
            return radius * x, radius * y


@njit(cache=True)
def gauss_pair(
    seed: int, stream: int, tick: int, observer: int, target: int
) -> tuple[float, float]:
    """Two independent standard normal numbers (Marsaglia's polar method: no trigonometry)."""
    key = hash_key(seed, stream, tick, observer, target)
    n = 0
    while True:
        x = 2.0 * key_uniform(key, n) - 1.0
        y = 2.0 * key_uniform(key, n + 1) - 1.0
        n += 2
        s = x * x + y * y
        if 0.0 < s < 1.0:
            f = math.sqrt(-2.0 * math.log(s) / s)
            return x * f, y * f


@njit(cache=True)
def clip_disc(x: float, y: float, bound: float) -> tuple[float, float]:
    """(x, y) scaled back onto the disc of radius bound when outside it."""
    n = math.sqrt(x * x + y * y)
    if n > bound:
        s = bound / max(n, 1e-300)
        return x * s, y * s
    return x, y


@njit(cache=True)
def walk_update(
    seed: int, stream: int, tick: int, observer: int, target: int, cx: float, cy: float,
    bound: float, walk_step: float,
) -> tuple[float, float]:  # fmt: skip
    """One step of the walk model from (cx, cy): a Gaussian step of sd walk_step x bound, then
    clipped back into the disc."""
    gx, gy = gauss_pair(seed, stream, tick, observer, target)
    sd = walk_step * bound
    return clip_disc(cx + sd * gx, cy + sd * gy, bound)


@njit(cache=True, inline="always")  # inlined: no per-call array refcounting
def sensing_error(
    model: int, seed: int, stream: int, tick: int, observer: int, target: int, bound: float,
    walk_state: F64, walk_step: float,
) -> tuple[float, float]:  # fmt: skip
    """The error of one (observer, target) pair at ``tick`` for model code ``model``
    (MODEL_CODES). For ``walk`` it advances ``walk_state[observer, target]`` in place."""
    if model == 0 or bound == 0.0:
        return 0.0, 0.0
    if model == 1:
        return disc_sample(seed, stream, tick, observer, target, bound)
    if model == 2:
        return disc_sample(seed, stream, BIAS_TICK, observer, target, bound)
    ex, ey = walk_update(
        seed, stream, tick, observer, target,
        walk_state[observer, target, 0], walk_state[observer, target, 1], bound, walk_step,
    )  # fmt: skip
    walk_state[observer, target, 0] = ex
    walk_state[observer, target, 1] = ey
    return ex, ey


@njit(cache=True)
def walk_start(
    seed: int, stream: int, n_obs: int, t0: int, t1: int, bound: float, out: F64
) -> None:
    """Fill out[:, t0:t1] with the walk's start (the bias sample of each pair)."""
    for i in range(n_obs):
        for j in range(t0, t1):
            out[i, j, 0], out[i, j, 1] = disc_sample(seed, stream, BIAS_TICK, i, j, bound)


@njit(cache=True)
def _draw_kernel(
    model: int, seed: int, tick: int, obs: I64, tgt: I64, mask: B1,
    pos_bound: float, vel_bound: float, walk_p: F64, walk_v: F64, walk_step: float,
    out_p: F64, out_v: F64,
) -> None:  # fmt: skip
    for i in range(tgt.shape[0]):
        o = obs[i]
        for k in range(tgt.shape[1]):
            if not mask[i, k]:
                out_p[i, k, 0] = out_p[i, k, 1] = 0.0
                out_v[i, k, 0] = out_v[i, k, 1] = 0.0
                continue
            j = tgt[i, k]
            out_p[i, k, 0], out_p[i, k, 1] = sensing_error(
                model, seed, STREAM_POS, tick, o, j, pos_bound, walk_p, walk_step
            )
            out_v[i, k, 0], out_v[i, k, 1] = sensing_error(
                model, seed, STREAM_VEL, tick, o, j, vel_bound, walk_v, walk_step
            )


@dataclass
class SensingError:
    """Error generator for ``n_observers`` x ``n_targets`` pairs (targets may grow, see ``grow``).

    ``draw`` keys each call by a tick: the one given, else a counter of calls (0, 1, ...)."""

    model: SensingModel
    pos_bound_m: float
    vel_bound_mps: float
    n_observers: int
    n_targets: int
    seed: int = 0
    walk_step: float = 0.05
    _tick: int = field(init=False, repr=False, default=0)
    _pos_state: F64 = field(init=False, repr=False)
    _vel_state: F64 = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.model not in SENSING_MODELS:
            raise ValueError(f"sensing model must be one of {SENSING_MODELS}, got {self.model!r}")
        if not (self.pos_bound_m >= 0.0 and self.vel_bound_mps >= 0.0):
            raise ValueError("sensing error bounds must be >= 0")
        self._pos_state = np.zeros((self.n_observers if self.model == "walk" else 0, 0, 2))
        self._vel_state = np.zeros_like(self._pos_state)
        n, self.n_targets = self.n_targets, 0
        self.grow(n)

    @property
    def code(self) -> int:
        return MODEL_CODES[self.model]

    def grow(self, n_targets: int) -> None:
        """Make room for at least n_targets targets (walk: new pairs start at their bias sample)."""
        have = self.n_targets
        if n_targets <= have:
            return
        if self.model == "walk":
            p = np.zeros((self.n_observers, n_targets, 2))
            v = np.zeros((self.n_observers, n_targets, 2))
            p[:, :have] = self._pos_state
            v[:, :have] = self._vel_state
            walk_start(
                self.seed, STREAM_POS, self.n_observers, have, n_targets, self.pos_bound_m, p
            )
            walk_start(
                self.seed, STREAM_VEL, self.n_observers, have, n_targets, self.vel_bound_mps, v
            )
            self._pos_state, self._vel_state = p, v
        self.n_targets = n_targets

    def walk_state(self) -> tuple[F64, F64]:
        """The walk's state arrays (n_observers, n_targets, 2) per stream ((0, 0, 2) for the others);
        the compiled tick advances them in place."""
        return self._pos_state, self._vel_state

    def draw(
        self, observers: I64, targets: I64, mask: B1 | None = None, tick: int | None = None
    ) -> tuple[F64, F64]:
        """Errors for pairs (observers[i], targets[i, k]): observers ``(N,)``, targets ``(N, K)``;
        ``mask`` ``(N, K)``: the slots to draw for (others get 0 and leave the walk alone).

        Returns (pos_err_m, vel_err_mps), each ``(N, K, 2)``, each of norm <= its bound.
        """
        obs = np.ascontiguousarray(observers, np.int64)
        tgt = np.ascontiguousarray(targets, np.int64)
        valid = (
            np.ones(tgt.shape, np.bool_) if mask is None else np.ascontiguousarray(mask, np.bool_)
        )
        if tgt.size and int(tgt[valid].max(initial=-1)) >= self.n_targets:
            self.grow(int(tgt[valid].max()) + 1)
        k = self._tick if tick is None else int(tick)
        self._tick = k + 1
        out_p = np.zeros((*tgt.shape, 2))
        out_v = np.zeros((*tgt.shape, 2))
        if self.model != "none" and tgt.size:
            _draw_kernel(
                self.code, self.seed, k, obs, tgt, valid, float(self.pos_bound_m),
                float(self.vel_bound_mps), self._pos_state, self._vel_state,
                float(self.walk_step), out_p, out_v,
            )  # fmt: skip
        return out_p, out_v
