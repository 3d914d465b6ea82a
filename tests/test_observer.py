"""The finite-time observer (eq. 18): finite-time convergence without wind deviation, bounded
error under bounded wind (Thm 4), and the discretisation's behaviour (D9)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from guidance.law import Law, ft_gain
from guidance.observer import ObserverState, observer_step
from sim_bridge.wind import WindField

from . import law_golden


@pytest.mark.parametrize(
    ("k", "alpha", "x0"), [(0.8538, 0.9, 3.0), (1.0, 0.5, 2.0), (2.0, 0.7, 10.0)]
)
def test_scalar_finite_time_settling(k: float, alpha: float, x0: float) -> None:
    """x' = -k x|x|^(alpha-1) reaches 0 at T = |x0|^(1-alpha) / (k (1-alpha)) (Theorem 3)."""
    t_analytic = abs(x0) ** (1 - alpha) / (k * (1 - alpha))
    dt = t_analytic / 20000
    x, t = x0, 0.0
    # settled when the next Euler step would cross zero: |x|^(1-alpha) < k dt (the chatter
    # floor of explicit Euler on a non-Lipschitz term, D9)
    while dt * k * ft_gain(abs(x), alpha) < 1.0 and t < 3 * t_analytic:
        x -= dt * k * x * ft_gain(abs(x), alpha)
        t += dt
    assert t == pytest.approx(t_analytic, rel=0.01)
    assert abs(x) < (k * dt) ** (1 / (1 - alpha)) + 1e-300


def _run(
    law: Law, wind: WindField, seconds: float, u0=(2.0, -1.0), move: bool = True, dt: float = 0.02
):
    """True plant eq. (1) with a held per sample (as the batch simulator does), observer eq. (18)."""
    c = law.c
    r = np.array([[0.0, 0.0]])
    u = np.array([list(u0)])
    obs = ObserverState.start(r)
    sub = 10
    hist = []
    for k in range(int(seconds / dt)):
        t = k * dt
        a = np.array([[math.sin(0.3 * t), math.cos(0.2 * t)]]) if move else -0.5 * (u + wind(r, t))
        obs = obs.with_command(a)
        for s in range(sub):
            h = dt / sub
            r = r + h * (u + wind(r, t + s * h)) + 0.5 * h * h * a
            u = u + h * a
        obs = obs.advance(c, r, dt)
        hist.append(
            (
                t + dt,
                float(np.linalg.norm(r - obs.r_hat_m)),
                float(np.linalg.norm(u - obs.u_hat_mps)),
            )
        )
    return np.array(hist), r, u, obs


def test_converges_in_finite_time_without_wind_deviation(law: Law) -> None:
    p = law.params
    h, *_ = _run(law, WindField("constant", p.w_av, p.delta_w), 120.0)
    below = np.nonzero(h[:, 1] < 1e-9)[0]
    assert below.size, "position error never reached 1e-9 m"
    t_hit = h[below[0], 0]
    assert t_hit < 60.0
    after = h[below[0] :]
    assert after[:, 1].max() < 1e-8 and after[:, 2].max() < 1e-7  # and it stays there


@pytest.mark.parametrize("kind", ["spatial", "spatiotemporal"])
def test_error_bounded_under_bounded_wind(law: Law, kind: str) -> None:
    p = law.params
    h, *_ = _run(law, WindField(kind, p.w_av, p.delta_w), 200.0)
    assert h[:, 1].max() < p.delta_e and h[:, 2].max() < p.delta_e  # eq. (28)
    assert h[:, 1].max() < 5.0  # and far inside it with the paper's gains


def test_stationary_in_spatial_wind_position_error_vanishes(law: Law) -> None:
    """Fig. 6: at rest in a wind w(r) that varies in space only, |r_e| -> 0 and
    u_e -> (w(r) - w_av), the local deviation the observer cannot tell from velocity."""
    p = law.params
    wind = WindField("spatial", p.w_av, p.delta_w)
    h, r, u, obs = _run(law, wind, 300.0, u0=(0.0, 0.0), move=False)
    assert h[-1, 1] < 1e-3
    dev = wind(r, 300.0) - np.array(p.w_av)
    assert (u - obs.u_hat_mps)[0] == pytest.approx(-dev[0], abs=0.02)
    assert np.linalg.norm(dev) > 0.1  # the test means something: the local deviation is not 0


def test_step_with_zero_or_bad_dt_is_identity(law: Law) -> None:
    r = np.array([[1.0, 2.0]])
    u = np.array([[0.5, 0.0]])
    e = np.array([[0.1, 0.0]])
    for dt in (0.0, -1.0, math.nan):
        r2, u2 = observer_step(law.c, r, u, e, np.zeros((1, 2)), dt)
        assert np.array_equal(r2, r) and np.array_equal(u2, u)


def test_long_gap_does_not_overshoot_the_measurement(law: Law) -> None:
    """D9: after a 5 s gap the k_3 correction moves r_hat at most onto the measurement."""
    c = law.c
    e = np.array([[0.2, 0.0]])
    a = -c.k_4 * ft_gain(0.2, c.alpha_2) * e  # makes u_hat' = 0: only the k_3 term moves r_hat
    r2, u2 = observer_step(c, np.zeros((1, 2)), -np.array([law.params.w_av]), e, a, 5.0)
    assert r2[0] == pytest.approx([0.2, 0.0], abs=1e-12)
    assert u2[0] == pytest.approx(-np.array(law.params.w_av))


@pytest.mark.parametrize("name", list(law_golden.PARAM_SETS))
def test_observer_matches_recorded_golden_outputs(name: str) -> None:
    """observer_step on the recorded states (NaN and inf included) for dt = 0.02, 5, 1e-6, 0, -1
    and NaN equals the outputs recorded before the kernels were restructured."""
    p, inp, want = law_golden.recorded(name)
    law_golden.assert_matches(law_golden.evaluate(p, inp), want, "obs_")


def test_arrays_of_different_shapes_are_refused(law: Law) -> None:
    z = np.zeros((2, 2))
    with pytest.raises(ValueError, match=r"must be \(N, 2\) each"):
        observer_step(law, z, z[:1], z, z, 0.02)
