"""Figures of a run directory (sim_bridge.figures): every file written, valid, and robust to the
degenerate runs a simulator can produce (no class B, one agent, one record, no pair in range,
NaN anywhere)."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from sim_bridge.figures import (
    GIF_NAME,
    PNG_NAMES,
    FiguresError,
    fig_snapshots,
    fig_speed_accel,
    load_run,
    main,
    panel_data,
    write_figures,
)
from sim_bridge.trajectory import Trajectory

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def make_run(
    d: Path,
    n_a: int = 3,
    n_b: int = 2,
    n_t: int = 200,
    *,
    all_inf: bool = False,
    nan: bool = False,
    metrics: bool = True,
) -> Path:
    """A synthetic run directory in the layout of sim_bridge.batch.save_run: class-A agents
    swap across a circle of radius 150 m, class-B bodies cross it; records at 10 Hz."""
    rng = np.random.default_rng(1)
    t = np.arange(n_t) * 0.1
    s = np.clip(t / max(t[-1], 1e-9), 0.0, 1.0)[:, None, None] if n_t else np.zeros((0, 1, 1))
    ang = 2 * np.pi * np.arange(n_a) / max(n_a, 1)
    start = 150.0 * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    goals = -start
    pos_a = start[None] + s * (goals - start)[None]
    pos_b = np.stack([np.linspace(-200, 200, n_t)] * 2, axis=1)[:, :, None] * np.ones((1, 1, n_b))
    pos_b = np.moveaxis(pos_b, 1, 2)[:, :n_b] if n_b else np.zeros((n_t, 0, 2))
    r_hat = pos_a + rng.normal(0, 0.3, pos_a.shape)
    u = np.gradient(pos_a, axis=0) / 0.1 if n_t > 1 else np.zeros_like(pos_a)
    sep = np.abs(np.linspace(-100, 100, n_t)) + 5.0
    sep[: n_t // 4] = np.inf
    if all_inf:
        sep[:] = np.inf
    arrays: dict[str, Any] = dict(
        t_s=t,
        pos_a_m=pos_a,
        pos_b_m=pos_b,
        r_hat_m=r_hat,
        u_hat_mps=u + 0.1,
        u_true_mps=u,
        u_id_mps=u * 1.1,
        accel_mps2=rng.normal(0, 1.0, pos_a.shape),
        speed_mps=np.full((n_t, n_a), 5.0),
        wind_goal_dev_mps=np.full((n_t, n_a), 1.9),
        min_sep_m=sep,
        goals_m=goals,
    )
    if nan:
        for k in ("pos_a_m", "pos_b_m", "r_hat_m", "u_hat_mps", "accel_mps2", "min_sep_m"):
            a = arrays[k]
            if a.size:
                a.reshape(-1)[:: max(1, a.size // 7)] = np.nan
        arrays["wind_goal_dev_mps"][:] = np.nan
    Trajectory(
        source="fts-scenario",
        agent_ids=tuple(f"a{i}" for i in range(n_a)),
        obstacle_ids=tuple(f"b{j}" for j in range(n_b)),
        d_m=4.0,
        d_s=29.0,
        R_c=101.5,
        Delta_e=np.nan if nan else 0.8824,
        **arrays,
    ).save(d)
    if metrics:
        fge = [float(v) for v in np.hypot(*(pos_a[-1] - goals).T)] if n_t else [None] * n_a
        (d / "metrics.json").write_text(
            json.dumps({"scenario": "synthetic", "final_goal_error_m": fge})
        )
    return d


def assert_figures(
    out: Path, paths: list[Path], gif: bool = True, multi_frame: bool = True
) -> None:
    names = list(PNG_NAMES) + ([GIF_NAME] if gif else [])
    assert [p.name for p in paths] == names
    for name in PNG_NAMES:
        p = out / name
        assert p.read_bytes()[:8] == PNG_SIGNATURE, name
        with Image.open(p) as im:
            im.verify()
        with Image.open(p) as im:
            assert im.format == "PNG"
            assert im.size[0] >= 400 and im.size[1] >= 300, (name, im.size)
    assert not list(out.glob("*.tmp*")), "temporary files left behind"
    if gif:
        with Image.open(out / GIF_NAME) as im:
            assert im.format == "GIF"
            assert im.n_frames > 1 if multi_frame else im.n_frames >= 1


def test_all_figures_written_and_valid(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    run = make_run(tmp_path / "run")
    out = tmp_path / "figs"
    with caplog.at_level(logging.WARNING, logger="sim_bridge.figures"):
        paths = write_figures(run, out)
    assert not caplog.records, "a clean run (inf = no pair in range) warns about nothing"
    assert_figures(out, paths)
    with Image.open(out / GIF_NAME) as im:
        assert im.n_frames == 150  # 200 records subsampled to max_frames


def test_default_out_dir_is_the_run_dir_and_no_gif(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", metrics=False)
    paths = write_figures(run, gif=False)
    assert_figures(run, paths, gif=False)
    assert not (run / GIF_NAME).exists()


def test_parallel_drawing_writes_the_same_set(tmp_path: Path) -> None:
    """A process pool draws what was asked, no more: PNGs and GIF each skippable."""
    run = make_run(tmp_path / "run")
    paths = write_figures(run, tmp_path / "par", workers=2, max_frames=4)
    assert [p.name for p in paths] == [*PNG_NAMES, GIF_NAME]
    assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
    only_gif = write_figures(run, tmp_path / "gif", pngs=False, workers=2, max_frames=4)
    assert [p.name for p in only_gif] == [GIF_NAME]
    assert write_figures(run, tmp_path / "none", pngs=False, gif=False, workers=2) == []
    assert not list((tmp_path / "gif").glob("*.png"))


@pytest.mark.parametrize(
    "kw",
    [
        dict(n_a=1, n_b=0),
        dict(n_t=1),
        dict(n_t=2, all_inf=True),
        dict(nan=True),
        dict(nan=True, n_b=0, all_inf=True),
    ],
    ids=["N=1,M=0", "T=1", "T=2,all-inf", "nan", "nan,M=0,all-inf"],
)
def test_degenerate_runs_do_not_raise(tmp_path: Path, kw: dict[str, object]) -> None:
    run = make_run(tmp_path / "run", **kw)  # type: ignore[arg-type]
    out = tmp_path / "figs"
    paths = write_figures(run, out, max_frames=6)
    assert_figures(out, paths, multi_frame=kw.get("n_t", 200) != 1)


def minimal(pos: np.ndarray, source: str = "fts-sim") -> Trajectory:
    """A record with the required fields only (what fts-sim alone has, less its extras)."""
    t, n = pos.shape[0], pos.shape[1]
    return Trajectory(
        source=source, t_s=np.arange(t, dtype=float), pos_a_m=pos, pos_b_m=np.zeros((t, 0, 2)),
        min_sep_m=np.full(t, np.inf), goals_m=np.zeros((n, 2)),
        agent_ids=tuple(f"a{i}" for i in range(n)), obstacle_ids=(),
        d_m=1.0, d_s=3.0, R_c=10.0, Delta_e=0.5,
    )  # fmt: skip


def test_missing_optional_arrays_are_plotted_as_missing(tmp_path: Path) -> None:
    d = tmp_path / "run"
    pos = np.zeros((5, 2, 2))
    pos[:, 1, 0] = np.arange(5.0)
    minimal(pos).save(d)
    run = load_run(d)
    data = panel_data(run)
    assert data["estimation_error/position"] is None and data["speed_accel/velocity"] is None
    paths = write_figures(d, gif=True, max_frames=5)
    assert_figures(d, paths)


def test_inf_and_huge_values_do_not_raise(tmp_path: Path) -> None:
    d = make_run(tmp_path / "run", n_t=20)
    tr = Trajectory.load(d)
    assert tr.accel_mps2 is not None and tr.speed_mps is not None
    tr.pos_a_m[3] = np.inf
    tr.pos_a_m[4, 0] = [1e308, -1e308]
    tr.accel_mps2[:] = np.inf
    tr.speed_mps[:] = -np.inf
    tr.save(d)
    (d / "metrics.json").write_text(json.dumps({"final_goal_error_m": ["x", None, 1.0]}))
    paths = write_figures(d, max_frames=4)
    assert_figures(d, paths)


def test_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FiguresError, match=r"trajectories\.npz: no such file"):
        write_figures(tmp_path)
    np.savez(tmp_path / "trajectories.npz", pos_a_m=np.zeros((4, 2, 2)))  # an old file
    with pytest.raises(FiguresError, match=r"trajectories\.npz: .*schema_version None found, 2"):
        write_figures(tmp_path)
    z = {k: v for k, v in np.load(make_run(tmp_path / "ok", n_t=4) / "trajectories.npz").items()}
    for change, message in (
        ({"schema_version": np.array(7)}, r"schema_version 7 found, 2 expected"),
        ({"pos_a_m": np.zeros((4, 2))}, r"pos_a_m has shape \(4, 2\), expected \(T, N, 2\)"),
        ({"t_s": np.zeros(3)}, r"t_s has shape \(3,\), expected \(4,\) \(T\)"),
        ({"min_sep_m": None}, r"min_sep_m missing"),
        ({"speed": np.zeros(4)}, r"unknown keys \['speed'\]"),
    ):
        bad = {k: v for k, v in {**z, **change}.items() if v is not None}
        np.savez(tmp_path / "trajectories.npz", **bad)
        with pytest.raises(FiguresError, match=message):
            write_figures(tmp_path)


def test_agent_and_snapshot_choices(tmp_path: Path) -> None:
    run = load_run(make_run(tmp_path / "run", n_t=300))
    out = tmp_path / "a.png"
    for agent in ("a2", 1, "0", None):
        assert fig_speed_accel(run, out, agent) == out
    with pytest.raises(FiguresError, match="not an agent id"):
        fig_speed_accel(run, out, "nobody")
    with pytest.raises(FiguresError, match="out of range"):
        fig_speed_accel(run, out, 7)
    for times in ([0.0, 5.0, 10.0, 15.0, 29.9], [12.0], [-5.0, 1e9]):
        assert fig_snapshots(run, out, times, trail_s=3.0, sensing=True) == out
    assert out.read_bytes()[:8] == PNG_SIGNATURE


def test_large_run_draws_every_figure(tmp_path: Path) -> None:
    """Scenario 5's size: 48 agents, 720 s at 10 Hz (7200 records), plus 20 class-B bodies.
    (How long that takes is a benchmark's question, not a test's.)"""
    run = make_run(tmp_path / "run", n_a=48, n_b=20, n_t=7200)
    paths = write_figures(run, tmp_path / "figs")
    assert_figures(tmp_path / "figs", paths)


def test_real_short_run(tmp_path: Path) -> None:
    """A real batch run (2 agents head-on plus one crossing class-B body), plotted."""
    yaml = tmp_path / "tiny.yaml"
    yaml.write_text(
        "schema_version: 1\n"
        "name: tiny\n"
        "duration_s: 40\n"
        "agents:\n"
        "  - {id: a0, start: [-60.0, 0.0], goal: [60.0, 0.0]}\n"
        "  - {id: a1, start: [60.0, 0.0], goal: [-60.0, 0.0]}\n"
        "obstacles:\n"
        "  - {id: b0, motion: constant, start: [0.0, -80.0], velocity: [0.0, 4.0]}\n"
        "wind: {kind: constant}\n"
        "sensing: {model: none}\n"
    )
    from sim_bridge.batch import run_scenario, save_run
    from sim_bridge.scenario import load_scenario

    sc, _ = load_scenario(yaml)
    run = save_run(run_scenario(sc), tmp_path / "run")
    paths = write_figures(run, max_frames=20)
    assert_figures(run, paths)


def test_cli(tmp_path: Path) -> None:
    run = make_run(tmp_path / "run", n_t=50)
    out = tmp_path / "figs"
    assert main([str(run), "--out", str(out), "--no-gif", "--agent", "a1", "--times", "0,2"]) == 0
    assert_figures(out, [out / n for n in PNG_NAMES], gif=False)
    assert main([str(tmp_path / "nowhere")]) == 2
    assert main([str(run), "--times", "zero"]) == 2
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge.figures",
            str(run),
            "--out",
            str(out),
            "--max-frames",
            "4",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / GIF_NAME).is_file()
    assert str(out / GIF_NAME) in proc.stdout
