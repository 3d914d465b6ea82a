"""The one trajectory record (sim_bridge.trajectory): save/load round trip, atomic write,
schema and shape checks with clear errors, the one minimum-separation computation, the merge of
journals onto the simulator's clock; the service's journal (flushed at records.flush_hz)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from guidance.errors import ConfigError
from guidance.service.config import load_service_config
from guidance.service.link import PositionSample
from guidance.service.records import JournalError, RunRecord, load
from sim_bridge.journals import read_journal
from sim_bridge.trajectory import (
    SCHEMA_VERSION,
    Journal,
    Trajectory,
    TrajectoryError,
    merge_journals,
    min_separation,
    pair_minima,
    resample,
)
from tests.test_service_units import EXAMPLE, make_controller, no_neighbours


def truth(n_t: int = 11, source: str = "fts-sim") -> Trajectory:
    """Two agents 10 m apart flying north at 1 m/s, one body at rest 30 m east; 10 Hz."""
    t = np.arange(n_t) * 0.1
    pos_a = np.stack([np.stack([t, np.zeros_like(t)], -1), np.stack([t, 10 + 0 * t], -1)], 1)
    pos_b = np.tile([[0.0, 30.0]], (n_t, 1, 1))
    aa, ab = min_separation(pos_a, pos_b, within_m=25.0)
    return Trajectory(
        source=source, t_s=t, pos_a_m=pos_a, pos_b_m=pos_b, min_sep_m=np.minimum(aa, ab),
        goals_m=np.array([[5.0, 0.0], [5.0, 10.0]]), agent_ids=("v0", "v1"),
        obstacle_ids=("b0",), d_m=1.0, d_s=3.0, R_c=25.0, Delta_e=0.5,
        u_true_mps=np.tile([[1.0, 0.0]], (n_t, 2, 1)),
    )  # fmt: skip


def test_round_trip_keeps_every_field_and_none_stays_none(tmp_path: Path) -> None:
    tr = truth()
    p = tr.save(tmp_path / "run")
    assert p == tmp_path / "run" / "trajectories.npz"
    assert not list((tmp_path / "run").glob("*.tmp*"))
    back = Trajectory.load(tmp_path / "run")
    assert back.source == "fts-sim" and back.agent_ids == ("v0", "v1") and back.R_c == 25.0
    for k in ("t_s", "min_sep_m", "goals_m"):  # float64 on disk
        assert np.array_equal(getattr(back, k), getattr(tr, k)), k
    for k in ("pos_a_m", "pos_b_m", "u_true_mps"):  # float32 on disk (schema 2), float64 back
        assert getattr(back, k).dtype == np.float64
        assert np.array_equal(getattr(back, k), getattr(tr, k).astype(np.float32)), k
    assert back.r_hat_m is None and back.flags is None  # absent, not invented
    with np.load(p) as z:
        assert "r_hat_m" not in z.files and int(z["schema_version"]) == SCHEMA_VERSION == 2
        assert z["pos_a_m"].dtype == np.float32 and z["t_s"].dtype == np.float64
    # overwriting replaces the file whole
    tr.with_(d_m=2.0).save(p)
    assert Trajectory.load(p).d_m == 2.0


def test_schema_1_float64_records_still_read(tmp_path: Path) -> None:
    tr = truth()
    p = tr.save(tmp_path, compress=True)
    z = dict(np.load(p))
    z["schema_version"] = np.array(1)
    z["pos_a_m"] = tr.pos_a_m  # schema 1 wrote float64
    np.savez_compressed(p, **z)
    back = Trajectory.load(p)
    assert np.array_equal(back.pos_a_m, tr.pos_a_m) and back.pos_a_m.dtype == np.float64


def test_schema_and_shape_errors_name_the_file(tmp_path: Path) -> None:
    p = truth().save(tmp_path)
    z = dict(np.load(p))
    z["schema_version"] = np.array(SCHEMA_VERSION + 1)
    np.savez(p, **z)
    with pytest.raises(TrajectoryError) as ei:
        Trajectory.load(tmp_path)
    msg = str(ei.value)
    assert (
        str(p) in msg
        and f"{SCHEMA_VERSION + 1} found" in msg
        and f"{SCHEMA_VERSION} expected" in msg
    )
    with pytest.raises(
        TrajectoryError, match=r"u_hat_mps has shape \(3, 2, 2\), expected \(11, 2, 2\)"
    ):
        truth().with_(u_hat_mps=np.zeros((3, 2, 2)))
    with pytest.raises(TrajectoryError, match=r"source 'mine'"):
        truth(source="mine")


def test_min_separation_matches_brute_force_within_range() -> None:
    rng = np.random.default_rng(3)
    pos_a = rng.uniform(-50, 50, (40, 5, 2))
    pos_b = rng.uniform(-50, 50, (40, 3, 2))
    aa, ab = min_separation(pos_a, pos_b, within_m=20.0)
    for k in range(40):
        daa = [np.hypot(*(pos_a[k, i] - pos_a[k, j])) for i in range(5) for j in range(i + 1, 5)]
        dab = [np.hypot(*(pos_a[k, i] - pos_b[k, j])) for i in range(5) for j in range(3)]
        want_aa = min((d for d in daa if d <= 20.0), default=math.inf)
        want_ab = min((d for d in dab if d <= 20.0), default=math.inf)
        assert aa[k] == pytest.approx(want_aa) and ab[k] == pytest.approx(want_ab)
    # listed pairs only (the batch's), over several instants
    ii, jj = np.array([0], np.int64), np.array([6], np.int64)  # agent 0 - body 1 (class B)
    a, b = pair_minima(pos_a[:4], pos_b[:4], ii, jj)
    assert np.isinf(a).all() and b == pytest.approx(np.hypot(*(pos_a[:4, 0] - pos_b[:4, 1]).T))


def test_resample_interpolates_holds_and_leaves_gaps() -> None:
    grid = np.arange(10) * 0.1
    rows_t = np.array([0.149, 0.249, 0.349, 0.749, 0.849])  # a 0.4 s outage in the middle
    rows = np.stack([rows_t * 2.0, -rows_t], -1)
    lin = resample(grid, rows_t, rows, False, 0.25)
    assert np.isnan(lin[:2]).all()  # before the first row: nothing, never extrapolated
    assert lin[2] == pytest.approx([0.4, -0.2]) and lin[3] == pytest.approx([0.6, -0.3])
    assert np.isnan(lin[4:8]).all()  # across the outage
    assert lin[8] == pytest.approx([1.6, -0.8]) and np.isnan(lin[9]).all()
    held = resample(grid, rows_t, rows, True, 0.25)
    assert held[2] == pytest.approx(rows[0]) and held[9] == pytest.approx(rows[4])
    assert np.isnan(held[6]).all()  # 0.6 s is 0.251 s after the last row before it


def test_merge_puts_estimates_on_the_truth_clock() -> None:
    tr = truth()
    ts = np.arange(3, 11) * 0.1 - 0.0007  # boot_ms truncation, started at 0.3 s

    def journal(east: float) -> Journal:
        k = ts.size
        return Journal(
            "v", ts, ts + 1e9, np.stack([ts, east + 0 * ts], -1), np.stack([ts, east + 0 * ts], -1),
            np.tile([1.0, 0.0], (k, 1)), np.tile([1.1, 0.0], (k, 1)), np.tile([0.0, 0.2], (k, 1)),
            np.full(k, 4, np.int64), np.tile([5.0, east], (k, 1)),
        )  # fmt: skip

    merged = merge_journals(tr, {"v0": journal(0.0), "v1": journal(10.0)})
    assert merged.source == "fts-swarm" and np.array_equal(merged.pos_a_m, tr.pos_a_m)
    assert merged.r_hat_m is not None and merged.flags is not None
    assert np.isnan(merged.r_hat_m[:3]).all() and (merged.flags[:3] == -1).all()
    err = np.hypot(*(merged.pos_a_m - merged.r_hat_m)[3:-1].transpose(2, 0, 1))
    assert err.max() < 1e-9  # same instants, interpolated exactly for this motion
    assert (merged.flags[3:] == 4).all()
    with pytest.raises(TrajectoryError, match="expected 'fts-sim'"):
        merge_journals(merged, {})


def test_journal_flushed_at_flush_hz_and_read_back(tmp_path: Path) -> None:
    now = [0.0]
    rec = RunRecord(tmp_path / "v0.csv", flush_hz=2.0, clock=lambda: now[0])
    c = make_controller(goal_m=(30.0, 0.0))

    def tick(k: int) -> None:
        r = c.tick(PositionSample(1000 + 20 * k, 0.1 * k, 0.0, -20.0), no_neighbours, True)
        assert r is not None
        rec.write(r, 1000.0 + 0.02 * k, True, c.goal_m)

    def rows_on_disk() -> int:
        return len((tmp_path / "v0.csv").read_text().splitlines()) - 2

    for k in range(5):
        tick(k)
    assert rows_on_disk() == 0 and rec.flushes == 0  # within 1 / flush_hz = 0.5 s
    now[0] = 0.5
    tick(5)
    assert rows_on_disk() == 6 and rec.flushes == 1
    tick(6)  # the ticks stop here: the main loop's poll flushes the row once it is due
    rec.poll()
    assert rows_on_disk() == 6
    now[0] = 1.0
    rec.poll()
    assert rows_on_disk() == 7 and rec.flushes == 2
    rec.poll()
    assert rec.flushes == 2  # nothing waiting: no flush
    rec.close()
    cols = load(tmp_path / "v0.csv")
    assert cols["t_s"].size == 7
    j = read_journal(tmp_path / "v0.csv", "v0")
    assert j.r_hat_m.shape == (7, 2) and j.t_s[1] == pytest.approx(1.02)
    # a cut last row (killed mid-write) is dropped; not a journal: a clear error
    with (tmp_path / "v0.csv").open("a") as f:
        f.write("7.000,1.0")
    assert load(tmp_path / "v0.csv")["t_s"].size == 7
    (tmp_path / "x.csv").write_text("t_s,wall_s\n1,2\n")
    with pytest.raises(JournalError, match=r"x\.csv: not a tick journal"):
        load(tmp_path / "x.csv")
    with pytest.raises(ValueError, match="flush_hz"):
        RunRecord(tmp_path / "y.csv", flush_hz=0.0)


def test_config_records_flush_hz() -> None:
    cfg, _ = load_service_config(EXAMPLE, ["records.flush_hz=4"])
    assert cfg.records.flush_hz == 4.0
    with pytest.raises(ConfigError, match=r"records\.flush_hz"):
        load_service_config(EXAMPLE, ["records.flush_hz=0"])
