"""The live run's figures are drawn from data: fts-swarm flies the 2-vehicle scenario of
tests/system/test_tools_live.py (PX4, a class-B body in range), merges the services' journals with
fts-sim's ground truth, and every panel of every figure has samples to draw (the merged record
opened through ``sim_bridge.figures.panel_data``, not just the PNG files)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from sim_bridge.figures import GIF_NAME, PNG_NAMES, load_run, panel_data
from sim_bridge.trajectory import Trajectory
from tests.system.fleet import SwarmRun
from tests.system.test_tools_live import LAW, scenario


def test_live_run_every_figure_panel_has_data(
    swarm: Callable[..., SwarmRun], tmp_path: Path
) -> None:
    run = swarm(scenario(tmp_path), "--dialect", "px4", "--timeout", "120")
    info = run.info()
    rc = run.wait(150.0)
    assert rc == 0, run.text()
    out = run.out
    m = json.loads((out / "metrics.json").read_text())
    tr = Trajectory.load(out)
    assert tr.source == "fts-swarm" and tr.positions_true and tr.agent_ids == ("v0", "v1")
    assert tr.R_c == LAW["R_c"] and tr.d_m == LAW["d_m"]
    # every service's journal was merged, over most of the flight
    assert set(m["journals"]) == {"v0", "v1"}
    assert all(c >= 0.3 * tr.n_t for c in m["journals"].values()), (m["journals"], tr.n_t)

    fig = load_run(out)
    data = {a: panel_data(fig, a) for a in ("v0", "v1")}
    for agent, panels in data.items():
        for key, y in panels.items():
            assert y is not None, f"{key}: no data in the live record"
            assert np.isfinite(y).any(), f"{key} ({agent}): an empty panel"
        vel = panels["speed_accel/velocity"]
        assert vel is not None
        assert np.isfinite(vel[:, 0]).any() and np.isfinite(vel[:, 1]).any()  # |u_hat|, |u_id|
    panels = data["v0"]
    # the min-distance figure draws what metrics.json reports (one computation): the pairs came
    # within R_c, and the closest approach plotted is the closest approach scored
    assert m["min_separation_m"] is not None
    sep = panels["min_distance"]
    assert sep is not None and np.isfinite(sep).any()
    assert float(np.nanmin(np.where(np.isfinite(sep), sep, np.nan))) == pytest.approx(
        m["min_separation_m"], abs=1e-6
    )
    # estimates are aligned with the truth (same clock): once the observer has converged the
    # position estimation error is within the law's bound on it
    pos_err = panels["estimation_error/position"]
    assert pos_err is not None
    late = pos_err[tr.n_t // 2 :]
    assert np.nanmedian(late) < LAW["delta_e"], np.nanmax(late)
    for name in (*PNG_NAMES, GIF_NAME):
        assert (out / name).stat().st_size > 1000, name
    run.assert_nothing_left(info)
