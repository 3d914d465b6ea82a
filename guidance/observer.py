"""The finite-time state observer of eq. (18), stepped with the real time between samples.

    r_hat' = u_hat + k_3 e |e|^(alpha_1 - 1) + w_av        (18a)
    u_hat' = a     + k_4 e |e|^(alpha_2 - 1)               (18b)

with e = y - r_hat the output error. One step propagates (r_hat, u_hat) from the previous
position sample to the current one, holding e and a constant over the interval (zero-order hold:
both were computed at the previous sample). Then the caller forms the new e = y - r_hat.

Discretisation (decision D9): explicit Euler with the real dt (plus the exact dt^2/2 term of the
held u_hat' in r_hat). The correction terms are not
Lipschitz at e = 0, so Euler overshoots when k |e|^(alpha-1) dt > 1; the k_3 correction is capped
so it never moves r_hat past the measurement (factor min(k_3 |e|^(alpha_1-1) dt, 1)). With the
paper's gains at 50 Hz the cap acts only for |e| < (k_3 dt)^(1/(1-alpha_1)) ~ 1e-17 m; it matters
after a long gap between samples. Start with r_hat(0) = y(0), u_hat(0) = 0 (Thm 4 relies on it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from numpy.typing import NDArray

from .constants import ConstantsArray, ConstantsLike, constants_of, ft_gain, load_constants

F64 = NDArray[np.float64]
_NO_GAINS = np.empty(0)  # _observer_rows without the gains (a constant in compiled code)


@njit(cache=True)
def _observer_kernel(
    carr: ConstantsArray, r_hat: F64, u_hat: F64, e: F64, a: F64, dt: float, r_out: F64, u_out: F64
) -> None:
    if not (
        r_hat.shape[1] == 2
        and u_hat.shape == r_hat.shape
        and e.shape == r_hat.shape
        and a.shape == r_hat.shape
    ):
        raise ValueError("observer_step: r_hat_m, u_hat_mps, e_m, a_mps2 must be (N, 2) each")
    _observer_rows(
        carr, r_hat, u_hat, e, a, dt, r_out, u_out, 0, r_hat.shape[0], _NO_GAINS, _NO_GAINS
    )


@njit(cache=True)
def _observer_rows(
    carr: ConstantsArray, r_hat: F64, u_hat: F64, e: F64, a: F64, dt: float, r_out: F64,
    u_out: F64, i0: int, i1: int, gain_1: F64, gain_2: F64,
) -> None:  # fmt: skip
    """``_observer_kernel``'s step for agents i0 .. i1-1 (the batch tick's blocks). gain_1,
    gain_2 (N,) or empty: k_3 |e|^(alpha_1 - 1) and k_4 |e|^(alpha_2 - 1) of this same e if
    known (the law's, ``guidance.law._law_rows``; NaN: not known), else computed here; the
    same numbers either way."""
    c = load_constants(carr[0])
    given = gain_1.shape[0] > 0
    for i in range(i0, i1):
        ex, ey = e[i, 0], e[i, 1]
        if given and not (math.isnan(gain_1[i]) or math.isnan(gain_2[i])):
            g1, g2 = gain_1[i], gain_2[i]
        else:
            en = math.sqrt(ex * ex + ey * ey)
            g1 = c.k_3 * ft_gain(en, c.alpha_1)
            g2 = c.k_4 * ft_gain(en, c.alpha_2)
        f1 = min(g1 * dt, 1.0)  # D9: never past the measurement
        # u_hat' is constant over the step (held a and e), so r_hat also gets its exact
        # dt^2/2 term: the plant integrates the same held a the same way (no forcing from
        # the discretisation itself).
        dux = a[i, 0] + g2 * ex
        duy = a[i, 1] + g2 * ey
        h = 0.5 * dt * dt
        r_out[i, 0] = r_hat[i, 0] + dt * (u_hat[i, 0] + c.w_av_x) + f1 * ex + h * dux
        r_out[i, 1] = r_hat[i, 1] + dt * (u_hat[i, 1] + c.w_av_y) + f1 * ey + h * duy
        u_out[i, 0] = u_hat[i, 0] + dt * dux
        u_out[i, 1] = u_hat[i, 1] + dt * duy


def observer_step(
    c: ConstantsLike, r_hat_m: F64, u_hat_mps: F64, e_m: F64, a_mps2: F64, dt_s: float
) -> tuple[F64, F64]:
    """Propagate eq. (18) over dt_s [s] for N agents; all arrays ``(N, 2)``. Returns new arrays.

    ``c``: the constants (``guidance.constants``), or what holds them (a ``guidance.law.Law``)."""
    r = np.ascontiguousarray(r_hat_m, dtype=np.float64)
    u = np.ascontiguousarray(u_hat_mps, dtype=np.float64)
    e = np.ascontiguousarray(e_m, dtype=np.float64)
    a = np.ascontiguousarray(a_mps2, dtype=np.float64)
    r_out = np.empty_like(r)
    u_out = np.empty_like(r)
    dt = float(dt_s) if math.isfinite(dt_s) and dt_s > 0.0 else 0.0
    _observer_kernel(constants_of(c), r, u, e, a, dt, r_out, u_out)
    return r_out, u_out


@dataclass(frozen=True)
class ObserverState:
    """r_hat_m, u_hat_mps, e_m (= y - r_hat at the last sample) and a_mps2 (last command): (N, 2)."""

    r_hat_m: F64
    u_hat_mps: F64
    e_m: F64
    a_mps2: F64

    @staticmethod
    def start(y0_m: F64, u_hat0_mps: F64 | None = None) -> ObserverState:
        """r_hat(0) = y(0) (Thm 4), u_hat(0) = 0 unless given, e = 0, a = 0."""
        y0 = np.array(y0_m, dtype=np.float64, copy=True)
        u0 = np.zeros_like(y0) if u_hat0_mps is None else np.array(u_hat0_mps, dtype=np.float64)
        return ObserverState(y0, u0, np.zeros_like(y0), np.zeros_like(y0))

    def advance(self, c: ConstantsLike, y_m: F64, dt_s: float) -> ObserverState:
        """Propagate over dt_s with the held e and a, then take the new sample y_m: e = y - r_hat."""
        r, u = observer_step(c, self.r_hat_m, self.u_hat_mps, self.e_m, self.a_mps2, dt_s)
        return ObserverState(r, u, np.asarray(y_m, dtype=np.float64) - r, self.a_mps2)

    def with_command(self, a_mps2: F64) -> ObserverState:
        return ObserverState(self.r_hat_m, self.u_hat_mps, self.e_m, np.asarray(a_mps2, np.float64))
