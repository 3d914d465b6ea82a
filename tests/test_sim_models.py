"""Wind, obstacles, sensing error and plants: the models the simulators share."""

from __future__ import annotations

import numpy as np
import pytest

from guidance.errors import ConfigError
from guidance.sensing import SensingError
from sim_bridge.obstacles import ObstacleSet, ObstacleSpec
from sim_bridge.plant import Plant
from sim_bridge.wind import WindBoundError, WindField


@pytest.mark.parametrize("kind", ["constant", "spatial", "spatiotemporal"])
def test_wind_within_bound_and_periodic(kind: str) -> None:
    w = WindField(kind, (5.86, 2.96), 1.92)
    rng = np.random.default_rng(0)
    p = rng.uniform(-3000, 3000, (2000, 2))
    for t in (0.0, 33.3, 900.0):
        dev = np.linalg.norm(w(p, t) - np.array([5.86, 2.96]), axis=1)
        assert dev.max() <= 1.92 + 1e-12
    if kind == "spatial":  # eq. (42): period 200 m in x and y
        assert np.allclose(w(p, 0.0), w(p + np.array([200.0, -200.0]), 0.0))
        assert dev.max() > 1.5  # and it does vary


def test_wind_bound_refused_with_named_point() -> None:
    with pytest.raises(WindBoundError, match=r"exceeds delta_w = 1.92"):
        WindField("spatial", (5.86, 2.96), 1.92, amplitude=1.1)
    with pytest.raises(WindBoundError):
        WindField("constant", (0.0, 0.0), 1.0, offset=(1.0, 0.5))
    with pytest.raises(ConfigError, match=r"wind\.kind"):
        WindField("gusty", (0.0, 0.0), 1.0)


@pytest.mark.parametrize("model", ["uniform", "bias", "walk"])
def test_sensing_error_never_exceeds_bound(model: str) -> None:
    s = SensingError(model, 5.0, 3.0, n_observers=4, n_targets=6, seed=1, walk_step=0.5)
    obs = np.arange(4)
    tgt = np.array([[1, 2, 3], [0, 2, 5], [0, 1, 4], [5, 4, 0]])
    seen = []
    for _ in range(500):
        dp, dv = s.draw(obs, tgt)
        assert np.linalg.norm(dp, axis=-1).max() <= 5.0 + 1e-12
        assert np.linalg.norm(dv, axis=-1).max() <= 3.0 + 1e-12
        seen.append(dp)
    arr = np.array(seen)
    if model == "bias":
        assert np.allclose(arr[0], arr[-1])  # constant per pair
    else:
        assert not np.allclose(arr[0], arr[-1])
    assert np.linalg.norm(arr, axis=-1).max() > 2.0  # uses the ball, not a tiny corner of it


def test_sensing_grows_for_new_targets() -> None:
    s = SensingError("bias", 1.0, 1.0, n_observers=1, n_targets=1, seed=0)
    dp, _ = s.draw(np.array([0]), np.array([[7]]))
    assert dp.shape == (1, 1, 2) and s.n_targets == 8


def test_obstacle_motions() -> None:
    specs = (
        ObstacleSpec("c", "constant", start=(0.0, 0.0), velocity=(1.0, 2.0)),
        ObstacleSpec(
            "w", "waypoints", waypoints=((0.0, 0.0), (10.0, 0.0)), speed_mps=2.0, loop=True
        ),
        ObstacleSpec("r", "circle", center=(5.0, 5.0), radius_m=10.0, speed_mps=1.0),
        ObstacleSpec(
            "v", "v_formation", count=5, start=(0.0, 0.0), velocity=(3.0, 0.0), spacing_m=20.0
        ),
    )
    obs = ObstacleSet(specs)
    assert obs.count == 8 and obs.ids[3:] == ("v-0", "v-1", "v-2", "v-3", "v-4")
    p, v = obs.state(2.0)
    assert p[0] == pytest.approx([2.0, 4.0])
    assert p[1] == pytest.approx([4.0, 0.0])
    p7, _ = obs.state(7.0)  # 14 m along a 20 m loop: on the way back
    assert p7[1] == pytest.approx([6.0, 0.0])
    assert np.linalg.norm(p[2] - [5.0, 5.0]) == pytest.approx(10.0)
    assert np.linalg.norm(v[2]) == pytest.approx(1.0)
    vf = p[3:]
    assert vf[0] == pytest.approx([6.0, 0.0])  # leader
    assert np.all(vf[1:, 0] < vf[0, 0])  # the V trails behind
    d = np.linalg.norm(vf[1] - vf[0])
    assert d == pytest.approx(20.0)
    assert obs.max_speed_mps() == pytest.approx(3.0)  # the fastest: the V swarm


def test_obstacle_spec_errors() -> None:
    with pytest.raises(ConfigError, match="waypoints"):
        ObstacleSpec("x", "waypoints", waypoints=((0.0, 0.0),), speed_mps=1.0)
    with pytest.raises(ConfigError, match="motion"):
        ObstacleSpec("x", "teleport")
    with pytest.raises(ConfigError, match="unique"):
        ObstacleSet((ObstacleSpec("x"), ObstacleSpec("x")))


def test_paper_plant_is_eq1() -> None:
    pl = Plant("paper", np.zeros((1, 2)), np.array([[1.0, 0.0]]))
    w = np.array([[0.5, 0.5]])
    pl.step(np.zeros((1, 2)), np.array([[0.0, 2.0]]), w, 0.1)
    # r += dt (u + w) + dt^2 a / 2, u += dt a
    assert pl.pos_m[0] == pytest.approx([0.15, 0.05 + 0.01])
    assert pl.vel_mps[0] == pytest.approx([1.0, 0.2])


def test_autopilot_plant_tracks_velocity_and_rejects_wind() -> None:
    pl = Plant(
        "autopilot",
        np.zeros((1, 2)),
        np.zeros((1, 2)),
        w_av_mps=(5.0, 0.0),
        delta_w_mps=2.0,
        residual_max_mps=0.3,
    )
    for _ in range(500):
        pl.step(np.array([[2.0, -1.0]]), np.zeros((1, 2)), np.array([[7.0, 0.0]]), 0.01)
    assert pl.vel_mps[0] == pytest.approx([2.0, -1.0], abs=1e-3)
    assert pl.ground_velocity()[0] == pytest.approx(
        [2.3, -1.0], abs=1e-3
    )  # residual 0.3 of a 2 m/s gust
