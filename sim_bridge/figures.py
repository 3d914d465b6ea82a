"""Figures of a run directory like the paper's (issue 3 item 6, docs/spec.md section 11).

Input: ``RUN_DIR/trajectories.npz``, the one trajectory record (``sim_bridge.trajectory``,
written by fts-scenario, fts-sim, fts-swarm or ``sim_bridge.journals``) and, if present,
``RUN_DIR/metrics.json``. ``panel_data`` is what each panel plots (a panel whose data the
record does not have says so). Output (PNG, one file each, written atomically):

- ``min_distance.png``: smallest true distance involving a class-A agent vs time, with d_m
  and d_s (paper Figs 5, 7, 17).
- ``final_goal_error.png``: final distance from the goal per class-A agent, with Delta_e.
- ``estimation_error.png``: |r_ie| = |r_i - r_hat_i|, |u_ie| = |u_i - u_hat_i| and
  |w(r_gi, t) - w_av| per agent vs time (Figs 6, 8).
- ``speed_accel.png``: |u_hat|, |u_id| (eq. 22) and |a| (eq. 27) of one agent (Fig. 9).
- ``snapshots.png``: positions with trails at a few instants, class-A blue with goals (x),
  class-B red (Figs 4, 10-16).
- ``run.gif``: the run animated (subsampled to at most ``max_frames`` frames).

Plot convention: positions are (north, east) [m]; maps show east on x and north on y, equal
axes. Non-finite samples (NaN, inf) are skipped, never plotted and never an error.

matplotlib is used through ``Figure`` + the Agg canvas only (no pyplot, no global backend
switch), so this works headless and inside other processes.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .trajectory import FILE_NAME, Trajectory, TrajectoryError

log = logging.getLogger(__name__)

F64 = NDArray[np.float64]

PNG_NAMES = (
    "min_distance.png",
    "final_goal_error.png",
    "estimation_error.png",
    "speed_accel.png",
    "snapshots.png",
)
GIF_NAME = "run.gif"
DPI = 110
HUGE = 1e12  # [m, m/s, m/s^2]: anything larger is a diverged value, not data
MAX_LINE_POINTS = 2000  # per curve; longer records are block-reduced (min or max kept)
BLUE = "tab:blue"
RED = "tab:red"
EAST_LABEL = "east [m]  (x)"
NORTH_LABEL = "north [m]  (y)"


class FiguresError(ValueError):
    """A run directory that cannot be plotted (missing or malformed trajectories), naming it."""


# ---------------------------------------------------------------------------------- input


@dataclass(frozen=True)
class RunData:
    """A run to plot: its record (``sim_bridge.trajectory.Trajectory``; values beyond HUGE
    turned to NaN), a name, and the final goal error per class-A agent (N,) [m]."""

    name: str
    traj: Trajectory
    final_goal_error_m: F64

    @property
    def n_a(self) -> int:
        return self.traj.n_a

    @property
    def n_b(self) -> int:
        return self.traj.n_b

    @property
    def n_t(self) -> int:
        return self.traj.n_t


def _sane(a: F64, key: str, path: Path) -> F64:
    """Values beyond HUGE (a diverged run) become NaN: matplotlib cannot place ticks on them."""
    bad = np.isfinite(a) & (np.abs(np.nan_to_num(a, posinf=0.0, neginf=0.0)) > HUGE)
    if bad.any():
        log.warning("%s: %s has %d values beyond %g, not plotted", path, key, int(bad.sum()), HUGE)
        a = np.where(bad, np.nan, a)
    return a


_PLOTTED = (
    "pos_a_m", "pos_b_m", "r_hat_m", "u_hat_mps", "u_true_mps", "u_id_mps", "accel_mps2",
    "speed_mps", "wind_goal_dev_mps", "goals_m",
)  # fmt: skip


def load_run(run_dir: str | Path) -> RunData:
    """Read ``run_dir/trajectories.npz`` (``Trajectory.load``) and ``metrics.json`` if present."""
    d = Path(run_dir)
    try:
        traj = Trajectory.load(d)
    except TrajectoryError as exc:
        raise FiguresError(str(exc)) from exc
    npz = d / FILE_NAME
    metrics: dict[str, Any] = {}
    mj = d / "metrics.json"
    if mj.is_file():
        try:
            loaded = json.loads(mj.read_text())
            if isinstance(loaded, dict):
                metrics = loaded
        except (OSError, json.JSONDecodeError) as exc:
            log.warning("%s: unreadable (%s); figures use the trajectories only", mj, exc)
    changes: dict[str, Any] = {}
    for key in _PLOTTED:
        a = getattr(traj, key)
        if a is not None:
            changes[key] = _sane(a, key, npz)
    if not np.all(np.isfinite(traj.t_s)):
        log.warning("%s: t_s not finite everywhere; the record index is used as time", npz)
        changes["t_s"] = np.arange(traj.n_t, dtype=np.float64)
    traj = traj.with_(**changes)
    fge = _final_goal_error(metrics, traj.pos_a_m, traj.goals_m)
    name = str(metrics.get("scenario") or d.resolve().name)
    return RunData(name=name, traj=traj, final_goal_error_m=fge)


def _final_goal_error(metrics: dict[str, Any], pos_a: F64, goals: F64) -> F64:
    """metrics.json's final_goal_error_m if it fits, else |r_i(T) - r_gi| from the record."""
    n_a = pos_a.shape[1]
    raw = metrics.get("final_goal_error_m")
    if isinstance(raw, list) and len(raw) == n_a:
        try:
            e = np.array([math.nan if v is None else float(v) for v in raw], dtype=np.float64)
            return np.where(np.abs(e) > HUGE, np.nan, e)
        except (TypeError, ValueError):
            log.warning("metrics.json final_goal_error_m is not numeric; computed from the record")
    if pos_a.shape[0] == 0:
        return np.full(n_a, np.nan)
    return np.asarray(np.hypot(*(pos_a[-1] - goals).T), dtype=np.float64)


# ------------------------------------------------------------------------- figure data


def panel_data(run: RunData, agent: str | int | None = None) -> dict[str, F64 | None]:
    """What every panel of every figure plots, by panel (None: the record has no such data;
    the panel then says so). Shapes: min_distance (T,); final_goal_error (N,);
    estimation_error/{position,velocity,wind} (T, N); speed_accel/velocity (T, 3) of the
    agent (|u_hat|, |u_id|, s_i); speed_accel/acceleration (T,); snapshots (T, N, 2) (also the
    GIF's). Tests open this to fail on an empty panel."""
    tr = run.traj
    i = _agent_index(run, agent)

    nan_t = np.full(tr.n_t, np.nan)
    vel = None
    if tr.u_hat_mps is not None or tr.u_id_mps is not None or tr.speed_mps is not None:
        vel = np.stack(
            [
                _norm(tr.u_hat_mps[:, i]) if tr.u_hat_mps is not None else nan_t,
                _norm(tr.u_id_mps[:, i]) if tr.u_id_mps is not None else nan_t,
                tr.speed_mps[:, i] if tr.speed_mps is not None else nan_t,
            ],
            axis=1,
        )
    return {
        "min_distance": tr.min_sep_m,
        "final_goal_error": run.final_goal_error_m,
        "estimation_error/position": (
            None if tr.r_hat_m is None else _norm(tr.pos_a_m - tr.r_hat_m)
        ),
        "estimation_error/velocity": (
            None
            if tr.u_hat_mps is None or tr.u_true_mps is None
            else _norm(tr.u_true_mps - tr.u_hat_mps)
        ),
        "estimation_error/wind": tr.wind_goal_dev_mps,
        "speed_accel/velocity": vel,
        "speed_accel/acceleration": None if tr.accel_mps2 is None else _norm(tr.accel_mps2[:, i]),
        "snapshots": tr.pos_a_m,
    }


# ------------------------------------------------------------------------------ helpers


def _norm(v: F64) -> F64:
    """|v| over the last axis (size 2)."""
    return np.asarray(np.hypot(v[..., 0], v[..., 1]), dtype=np.float64)


def _block_reduce(t_s: F64, y: F64, how: str, max_points: int = MAX_LINE_POINTS) -> tuple[F64, F64]:
    """Shorten (T,) / (T, K) curves to <= max_points per curve, keeping each block's min or max
    so the extremes (a near miss, an error peak) survive the downsampling. NaN is ignored."""
    n = t_s.shape[0]
    k = max(1, math.ceil(n / max_points))
    if k == 1:
        return t_s, y
    nb = math.ceil(n / k)
    pad = nb * k - n
    yy = np.concatenate([y, np.full((pad, *y.shape[1:]), np.nan)]) if pad else y
    yy = yy.reshape(nb, k, *y.shape[1:])
    red = np.fmin if how == "min" else np.fmax
    return t_s[::k], np.asarray(red.reduce(yy, axis=1), dtype=np.float64)


def _finite(y: F64) -> F64:
    """y with non-finite entries turned to NaN (matplotlib leaves gaps at NaN)."""
    return np.where(np.isfinite(y), y, np.nan)


def _bounds(*arrays: F64, margin: float = 0.06) -> tuple[float, float, float, float]:
    """(east_min, east_max, north_min, north_max) over (..., 2) (north, east) arrays, square."""
    pts = [a.reshape(-1, 2) for a in arrays if a.size]
    allp = np.concatenate(pts) if pts else np.zeros((0, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if allp.shape[0] == 0:
        return -1.0, 1.0, -1.0, 1.0
    n0, e0 = allp.min(axis=0)
    n1, e1 = allp.max(axis=0)
    with np.errstate(over="ignore", invalid="ignore"):
        half = max(n1 - n0, e1 - e0, 2.0) * (0.5 + margin)
        nc, ec = 0.5 * (n0 + n1), 0.5 * (e0 + e1)
    if not all(
        math.isfinite(v) for v in (half, nc, ec, ec + half, nc + half, ec - half, nc - half)
    ):
        return -1.0, 1.0, -1.0, 1.0  # positions near the float limit: nothing sensible to frame
    return float(ec - half), float(ec + half), float(nc - half), float(nc + half)


def _new_figure(w_in: float, h_in: float, dpi: float = DPI) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w_in, h_in), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save_atomic(fig: Any, path: Path, dpi: float = DPI) -> Path:
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    try:
        fig.savefig(tmp, format="png", dpi=dpi)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def _no_data(ax: Any, text: str) -> None:
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _hline(ax: Any, y: float, **kw: Any) -> None:
    if math.isfinite(y):
        ax.axhline(y, **kw)


def _agent_colors(n: int) -> list[Any]:
    """One colour per agent; blue-ish family so class A reads as blue in every figure."""
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(0.15 + 0.7 * i / max(n - 1, 1)) for i in range(n)]


def _maybe_log(ax: Any, y: F64, extra: Sequence[float] = ()) -> None:
    """Log y axis when the finite positive values span more than a decade and a half."""
    v = y[np.isfinite(y) & (y > 0.0)]
    vals = np.concatenate([v, [e for e in extra if math.isfinite(e) and e > 0.0]])
    if vals.size and v.size == np.count_nonzero(np.isfinite(y)) and vals.max() > 30 * vals.min():
        ax.set_yscale("log")


# ------------------------------------------------------------------------------ figures


def fig_min_distance(run: RunData, path: Path) -> Path:
    """Paper Figs 5, 7, 17 (safety): the smallest true distance involving a class-A agent."""
    fig = _new_figure(7.0, 4.0)
    ax = fig.add_subplot()
    t, y = _block_reduce(run.traj.t_s, _finite(run.traj.min_sep_m), "min")
    ok = np.isfinite(y)
    if ok.any():
        ax.plot(t, y, color=BLUE, lw=1.2, label="min distance (true, any pair with class A)")
        i = int(np.nanargmin(y))
        ax.plot(
            t[i], y[i], "o", color=BLUE, ms=5, label=f"overall min {y[i]:.2f} m at {t[i]:.0f} s"
        )
        _maybe_log(ax, y, (run.traj.d_m,))
    else:
        _no_data(ax, "no pair within sensing range R_c during the run")
    _hline(ax, run.traj.d_m, color=RED, lw=1.5, label=f"d_m = {run.traj.d_m:g} m (safety bound)")
    _hline(ax, run.traj.d_s, color="0.3", lw=1.0, ls="--", label=f"d_s = {run.traj.d_s:g} m")
    if run.n_t and run.traj.t_s[-1] > run.traj.t_s[0]:
        ax.set_xlim(run.traj.t_s[0], run.traj.t_s[-1])  # gaps: no pair within R_c then
    ax.set_xlabel("time t [s]   (gaps: no pair within R_c)")
    ax.set_ylabel("minimum inter-agent distance [m]")
    ax.set_title(f"{run.name}: safety (minimum inter-agent distance)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save_atomic(fig, path)


def fig_final_goal_error(run: RunData, path: Path) -> Path:
    """Paper Figs 5, 7, 17 (convergence): final distance from the goal per class-A agent."""
    n = run.n_a
    fig = _new_figure(max(6.0, min(14.0, 2.0 + 0.22 * n)), 4.0)
    ax = fig.add_subplot()
    e = _finite(run.final_goal_error_m)
    x = np.arange(n)
    fin = e[np.isfinite(e)]
    pos = fin[fin > 0.0]
    # Errors orders of magnitude below Delta_e are invisible on a linear axis: go log then.
    log_axis = (
        bool(pos.size) and math.isfinite(run.traj.Delta_e) and fin.max() < 0.1 * run.traj.Delta_e
    )
    floor = 10.0 ** (math.floor(math.log10(pos.min())) - 1) if log_axis else 0.0
    heights = np.nan_to_num(e, nan=floor) - floor
    ax.bar(x, heights, bottom=floor, color=BLUE, label="final distance from goal")
    zero = np.isfinite(e) & (e <= 0.0)
    if log_axis and zero.any():
        ax.plot(x[zero], np.full(int(zero.sum()), 1.5 * floor), "v", color=BLUE, ms=4, label="0 m")
    bad = ~np.isfinite(e)
    if bad.any():
        ax.plot(x[bad], np.full(int(bad.sum()), floor), "x", color="0.4", label="no finite value")
    _hline(
        ax, run.traj.Delta_e, color=RED, lw=1.5, ls="--", label=f"Delta_e = {run.traj.Delta_e:g} m"
    )
    ax.set_xticks(x)
    ax.set_xticklabels(
        run.traj.agent_ids, rotation=90 if n > 12 else 0, fontsize=7 if n > 24 else 9
    )
    ax.set_xlabel("class-A agent")
    ax.set_ylabel("final distance from goal [m]" + ("  (log)" if log_axis else ""))
    top = np.nanmax(np.concatenate([fin, [run.traj.Delta_e, 0.0]]))
    if log_axis:
        ax.set_yscale("log")
        ax.set_ylim(floor, 3.0 * top)
    elif math.isfinite(top) and top > 0.0:
        ax.set_ylim(0.0, 1.15 * top)
    worst = f"max {np.nanmax(e):.3g} m" if np.isfinite(e).any() else "no finite value"
    ax.set_title(f"{run.name}: convergence (final distance from goal, {worst})")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save_atomic(fig, path)


def fig_estimation_error(run: RunData, path: Path) -> Path:
    """Paper Figs 6, 8: |r_ie|, |u_ie| and |w(r_gi, t) - w_av| for every class-A agent."""
    fig = _new_figure(7.5, 7.0)
    axs = fig.subplots(3, 1, sharex=True)
    data = panel_data(run)
    measured = not run.traj.positions_true  # service journals alone: y, not the truth
    curves = (
        (
            "estimation_error/position",
            "|y_i - r_hat_i| [m]" if measured else "|r_ie| = |r_i - r_hat_i| [m]",
            "output error (measured y, no ground truth)" if measured
            else "position estimation error",
        ),
        ("estimation_error/velocity", "|u_ie| = |u_i - u_hat_i| [m/s]", "velocity estimation error"),
        ("estimation_error/wind", "|w(r_gi, t) - w_av| [m/s]", "wind deviation at the goal"),
    )  # fmt: skip
    colors = _agent_colors(run.n_a)
    for ax, (key, ylabel, what) in zip(axs, curves, strict=True):
        y_full = data[key]
        if y_full is None:
            _no_data(ax, f"{what}: not in this record ({run.traj.source})")
        else:
            t, y = _block_reduce(run.traj.t_s, _finite(y_full), "max")
            if np.isfinite(y).any():
                for i in range(run.n_a):
                    lbl = run.traj.agent_ids[i] if run.n_a <= 8 else None
                    ax.plot(t, y[:, i], color=colors[i], lw=0.8, alpha=0.85, label=lbl)
            else:
                _no_data(ax, f"no finite {what}")
        ax.set_ylabel(ylabel, fontsize=9)
        ax.set_title(what, fontsize=9)
        ax.grid(True, alpha=0.3)
    if 0 < run.n_a <= 8 and axs[0].lines:
        axs[0].legend(loc="best", fontsize=7, ncols=min(run.n_a, 4))
    elif run.n_a > 8:
        axs[0].text(
            0.99, 0.95, f"{run.n_a} agents, one line each", transform=axs[0].transAxes,
            ha="right", va="top", fontsize=8,
        )  # fmt: skip
    axs[-1].set_xlabel("time t [s]")
    fig.suptitle(f"{run.name}: estimation errors and wind deviation at the goal")
    return _save_atomic(fig, path)


def _agent_index(run: RunData, agent: str | int | None) -> int:
    if agent is None:
        return 0
    if isinstance(agent, int) or (isinstance(agent, str) and agent not in run.traj.agent_ids):
        try:
            i = int(agent)
        except ValueError:
            raise FiguresError(
                f"agent {agent!r}: not an agent id ({', '.join(run.traj.agent_ids[:8])}...)"
            ) from None
        if not 0 <= i < run.n_a:
            raise FiguresError(f"agent index {i}: out of range 0..{run.n_a - 1}")
        return i
    return run.traj.agent_ids.index(agent)


def fig_speed_accel(run: RunData, path: Path, agent: str | int | None = None) -> Path:
    """Paper Fig. 9: velocity and acceleration magnitudes of one class-A agent."""
    i = _agent_index(run, agent)
    data = panel_data(run, i)
    fig = _new_figure(7.0, 5.5)
    ax_v, ax_a = fig.subplots(2, 1, sharex=True)
    vel = data["speed_accel/velocity"]
    if vel is None:
        _no_data(ax_v, f"no velocity in this record ({run.traj.source})")
    else:
        t, v = _block_reduce(run.traj.t_s, _finite(vel), "max")
        labels = (
            "|u_hat| (observer velocity)", "|u_id| (desired velocity, eq. 22)", "s_i (speed)"
        )  # fmt: skip
        styles = (
            dict(color=BLUE, lw=1.2),
            dict(color="tab:orange", lw=1.0),
            dict(color="0.4", lw=1.0, ls=":"),
        )
        if np.isfinite(v).any():
            for k in range(3):
                if np.isfinite(v[:, k]).any():  # s_i: not in a live record
                    ax_v.plot(t, v[:, k], label=labels[k], **styles[k])
            ax_v.legend(loc="best", fontsize=8)
        else:
            _no_data(ax_v, "no finite velocity")
    ax_v.set_ylabel("velocity magnitude [m/s]")
    ax_v.grid(True, alpha=0.3)
    acc = data["speed_accel/acceleration"]
    if acc is None:
        _no_data(ax_a, f"no acceleration in this record ({run.traj.source})")
    else:
        t, a = _block_reduce(run.traj.t_s, _finite(acc), "max")
        if np.isfinite(a).any():
            ax_a.plot(t, a, color=RED, lw=1.0, label="|a| (command, eq. 27)")
            ax_a.legend(loc="best", fontsize=8)
        else:
            _no_data(ax_a, "no finite acceleration")
    ax_a.set_ylabel("acceleration magnitude [m/s²]")
    ax_a.set_xlabel("time t [s]")
    ax_a.grid(True, alpha=0.3)
    fig.suptitle(f"{run.name}: speed and acceleration of agent {run.traj.agent_ids[i]}")
    return _save_atomic(fig, path)


def _trail(pos: F64, k: int, k0: int, max_points: int = 80) -> list[F64]:
    """Per body, its (east, north) polyline over records k0..k (at most max_points vertices,
    the last one at k); (T, M, 2) (north, east) in. Long polylines dominate the draw time."""
    step = max(1, math.ceil((k - k0 + 1) / max_points))
    idx = np.arange(k, k0 - 1, -step)[::-1]
    seg = pos[idx]
    return [seg[:, j, ::-1] for j in range(pos.shape[1])]


def _draw_map(
    ax: Any, run: RunData, k: int, trail_k: int, bounds: tuple[float, float, float, float],
    sensing: bool,
) -> None:  # fmt: skip
    from matplotlib.collections import LineCollection

    k0 = max(0, k - trail_k)
    g = run.traj.goals_m
    ax.plot(g[:, 1], g[:, 0], "x", color=BLUE, ms=5, mew=1.2, alpha=0.7, label="goal (class A)")
    if run.n_t:
        ax.add_collection(
            LineCollection(_trail(run.traj.pos_a_m, k, k0), colors=BLUE, lw=0.8, alpha=0.5)
        )
        pa = run.traj.pos_a_m[k]
        ax.plot(pa[:, 1], pa[:, 0], "o", color=BLUE, ms=4, label="class A")
        if sensing and math.isfinite(run.traj.R_c):
            from matplotlib.patches import Circle

            for p in pa[np.all(np.isfinite(pa), axis=1)]:
                ax.add_patch(
                    Circle((p[1], p[0]), run.traj.R_c, fill=False, color=BLUE, lw=0.4, alpha=0.3)
                )
        if run.n_b:
            ax.add_collection(
                LineCollection(_trail(run.traj.pos_b_m, k, k0), colors=RED, lw=0.8, alpha=0.5)
            )
            pb = run.traj.pos_b_m[k]
            ax.plot(pb[:, 1], pb[:, 0], "D", color=RED, ms=3.5, label="class B")
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.25)


def _snapshot_indices(run: RunData, times_s: Sequence[float] | None, n: int) -> list[int]:
    if run.n_t == 0:
        return [0]
    if times_s:
        ks = np.searchsorted(run.traj.t_s, np.asarray(times_s, dtype=np.float64)).clip(
            0, run.n_t - 1
        )
    else:
        ks = np.linspace(0, run.n_t - 1, min(n, run.n_t)).round().astype(int)
    return sorted({int(k) for k in ks})


def _record_dt(run: RunData) -> float:
    if run.n_t < 2:
        return 1.0
    dt = float(np.median(np.diff(run.traj.t_s)))
    return dt if dt > 0.0 and math.isfinite(dt) else 1.0


def fig_snapshots(
    run: RunData,
    path: Path,
    times_s: Sequence[float] | None = None,
    trail_s: float | None = None,
    sensing: bool = False,
) -> Path:
    """Paper Figs 4, 10-16: positions at a few instants, with the trails of the last trail_s."""
    ks = _snapshot_indices(run, times_s, 4)
    ncol = min(3, len(ks)) if len(ks) != 4 else 2
    nrow = math.ceil(len(ks) / ncol)
    fig = _new_figure(4.2 * ncol + 0.3, 4.2 * nrow + 0.6)
    axs = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).reshape(-1)
    duration = float(run.traj.t_s[-1] - run.traj.t_s[0]) if run.n_t else 0.0
    trail = trail_s if trail_s is not None else max(duration / 4.0, 1.0)
    trail_k = max(1, round(trail / _record_dt(run)))
    bounds = _bounds(run.traj.pos_a_m, run.traj.pos_b_m, run.traj.goals_m)
    for ax, k in zip(axs, ks, strict=False):
        _draw_map(ax, run, k, trail_k, bounds, sensing)
        t = run.traj.t_s[k] if run.n_t else 0.0
        ax.set_title(f"T = {t:.0f} s", fontsize=10)
        ax.set_xlabel(EAST_LABEL, fontsize=9)
        ax.set_ylabel(NORTH_LABEL, fontsize=9)
    for ax in axs[len(ks) :]:
        ax.set_axis_off()
    axs[0].legend(loc="upper left", fontsize=7)
    fig.suptitle(f"{run.name}: snapshots, trails of the last {trail:.0f} s")
    return _save_atomic(fig, path)


def write_gif(
    run: RunData,
    path: Path,
    max_frames: int = 150,
    fps: int = 15,
    dpi: float = 80,
    trail_s: float | None = None,
) -> Path:
    """The run animated: <= max_frames frames, trails, class A blue, class B red, time in title.

    Frames are blitted (the axes, ticks and goals drawn once, only trails, dots and the title
    redrawn) and handed to Pillow with one shared palette: what ``PillowWriter`` does, at about
    a tenth of its cost, since it re-renders and re-lays-out the whole figure per frame."""
    from matplotlib.collections import LineCollection
    from PIL import Image

    n_frames = max(1, min(max_frames, run.n_t))
    ks = np.linspace(0, max(run.n_t - 1, 0), n_frames).round().astype(int)
    duration = float(run.traj.t_s[-1] - run.traj.t_s[0]) if run.n_t else 0.0
    trail = trail_s if trail_s is not None else max(duration / 6.0, 1.0)
    trail_k = max(1, round(trail / _record_dt(run)))
    fig = _new_figure(6.0, 6.2, dpi=dpi)
    ax = fig.add_subplot()
    bounds = _bounds(run.traj.pos_a_m, run.traj.pos_b_m, run.traj.goals_m)
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.25)
    ax.set_xlabel(EAST_LABEL)
    ax.set_ylabel(NORTH_LABEL)
    g = run.traj.goals_m
    ax.plot(g[:, 1], g[:, 0], "x", color=BLUE, ms=5, alpha=0.7, label="goal")
    trail_a = LineCollection([], colors=BLUE, lw=0.8, alpha=0.5, animated=True)
    trail_b = LineCollection([], colors=RED, lw=0.8, alpha=0.5, animated=True)
    ax.add_collection(trail_a)
    ax.add_collection(trail_b)
    (dots_a,) = ax.plot([], [], "o", color=BLUE, ms=4, label="class A", animated=True)
    lbl_b = "class B" if run.n_b else "_class B"  # no legend entry without class B
    (dots_b,) = ax.plot([], [], "D", color=RED, ms=3.5, label=lbl_b, animated=True)
    ax.legend(loc="upper left", fontsize=7)
    title = ax.set_title(f"{run.name}   T = {0.0:6.1f} s", animated=True)
    canvas = fig.canvas
    canvas.draw()  # lays out with a title in place, then freezes the layout
    fig.set_layout_engine("none")
    background = canvas.copy_from_bbox(fig.bbox)
    frames: list[Any] = []
    palette: Any = None
    for k in ks:
        k = int(k)
        t = 0.0
        if run.n_t:
            k0 = max(0, k - trail_k)
            trail_a.set_segments(_trail(run.traj.pos_a_m, k, k0))
            dots_a.set_data(run.traj.pos_a_m[k, :, 1], run.traj.pos_a_m[k, :, 0])
            trail_b.set_segments(_trail(run.traj.pos_b_m, k, k0))
            dots_b.set_data(run.traj.pos_b_m[k, :, 1], run.traj.pos_b_m[k, :, 0])
            t = float(run.traj.t_s[k])
        title.set_text(f"{run.name}   T = {t:6.1f} s")
        canvas.restore_region(background)
        for artist in (trail_a, trail_b, dots_a, dots_b):
            ax.draw_artist(artist)
        fig.draw_artist(title)
        rgb = Image.fromarray(np.asarray(canvas.buffer_rgba())[..., :3])
        if palette is None:
            palette = rgb.quantize(colors=128, method=Image.Quantize.MEDIANCUT)
        frames.append(rgb.quantize(palette=palette, dither=Image.Dither.NONE))
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    try:
        frames[0].save(
            tmp,
            format="GIF",
            save_all=True,
            append_images=frames[1:],
            duration=int(1000 / fps),
            loop=0,
        )
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


# ----------------------------------------------------------------------------------- API


def write_figures(
    run_dir: str | Path,
    out_dir: str | Path | None = None,
    gif: bool = True,
    *,
    agent: str | int | None = None,
    snapshot_times_s: Sequence[float] | None = None,
    trail_s: float | None = None,
    max_frames: int = 150,
    sensing_circles: bool = False,
    pngs: bool = True,
    workers: int = 1,
) -> list[Path]:
    """Write the figures of ``run_dir`` into ``out_dir`` (default: ``run_dir``); returns paths.

    ``agent`` (id or index) picks the agent of speed_accel.png (default: the first);
    ``snapshot_times_s`` the instants of snapshots.png (default: 4 evenly spaced);
    ``trail_s`` the trail length (default: a quarter of the run, a sixth in the GIF).
    ``pngs``, ``gif``: which to draw. ``workers`` > 1: drawn in that many processes (a
    process pool; each loads the record itself), the GIF first, as it is the longest.
    """
    opts = {
        "agent": agent,
        "snapshot_times_s": snapshot_times_s,
        "trail_s": trail_s,
        "max_frames": max_frames,
        "sensing_circles": sensing_circles,
    }
    names = ([GIF_NAME] if gif else []) + (list(PNG_NAMES) if pngs else [])
    if workers > 1 and len(names) > 1:
        load_run(run_dir)  # bad input is an error here, in this process, before any worker
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(workers, len(names))) as pool:
            futures = [pool.submit(_draw_some, run_dir, out_dir, [n], opts) for n in names]
            done = [f.result() for f in futures]
        by_name = {p.name: p for ps in done for p in ps}
        return [by_name[n] for n in (*PNG_NAMES, GIF_NAME) if n in by_name]
    return _draw_some(run_dir, out_dir, [n for n in (*PNG_NAMES, GIF_NAME) if n in names], opts)


def _draw_some(
    run_dir: str | Path, out_dir: str | Path | None, names: list[str], opts: dict[str, Any]
) -> list[Path]:
    """Draw the named figures of ``run_dir`` (one process: ``write_figures`` or a worker)."""
    agent = opts["agent"]
    snapshot_times_s = opts["snapshot_times_s"]
    trail_s = opts["trail_s"]
    max_frames = opts["max_frames"]
    sensing_circles = opts["sensing_circles"]
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir is not None else Path(run_dir)
    out.mkdir(parents=True, exist_ok=True)
    jobs: list[tuple[str, Callable[[], Path]]] = [
        ("min_distance.png", lambda: fig_min_distance(run, out / "min_distance.png")),
        ("final_goal_error.png", lambda: fig_final_goal_error(run, out / "final_goal_error.png")),
        ("estimation_error.png", lambda: fig_estimation_error(run, out / "estimation_error.png")),
        ("speed_accel.png", lambda: fig_speed_accel(run, out / "speed_accel.png", agent)),
        (
            "snapshots.png",
            lambda: fig_snapshots(
                run, out / "snapshots.png", snapshot_times_s, trail_s, sensing_circles
            ),
        ),
    ]
    jobs.append((GIF_NAME, lambda: write_gif(run, out / GIF_NAME, max_frames, trail_s=trail_s)))
    jobs = [j for j in jobs if j[0] in names]
    paths: list[Path] = []
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        # All-NaN slices and log axes with nothing positive are handled; their warnings are noise.
        warnings.simplefilter("ignore", RuntimeWarning)
        warnings.simplefilter("ignore", UserWarning)
        for name, job in jobs:
            t0 = time.perf_counter()
            paths.append(job())
            log.debug("%s written in %.2f s", name, time.perf_counter() - t0)
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_bridge.figures RUN_DIR [--out DIR] [--no-gif]``; 0 ok, 2 bad input."""
    ap = argparse.ArgumentParser(
        prog="python -m sim_bridge.figures",
        description="Figures (PNG, GIF) of an fts-scenario run directory, like the paper's.",
    )
    ap.add_argument("run_dir", help="directory with trajectories.npz (and metrics.json)")
    ap.add_argument("--out", default=None, help="output directory (default: RUN_DIR)")
    ap.add_argument("--no-gif", action="store_true", help="skip the animated GIF (the slow part)")
    ap.add_argument("--no-png", action="store_true", help="skip the PNG figures")
    ap.add_argument(
        "--workers", type=int, default=1, help="draw in this many processes (default 1)"
    )
    ap.add_argument("--agent", default=None, help="agent id or index for speed_accel.png")
    ap.add_argument(
        "--times", default=None, help="snapshot instants [s], comma separated (e.g. 0,280,420,700)"
    )
    ap.add_argument("--trail-s", type=float, default=None, help="trail length [s]")
    ap.add_argument("--max-frames", type=int, default=150, help="GIF frames at most")
    ap.add_argument("--sensing", action="store_true", help="draw the R_c circles in snapshots")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        times = [float(s) for s in args.times.split(",") if s.strip()] if args.times else None
    except ValueError:
        log.error("--times %r: expected numbers separated by commas", args.times)
        return 2
    if args.max_frames < 1:
        log.error("--max-frames %d: must be >= 1", args.max_frames)
        return 2
    t0 = time.perf_counter()
    try:
        paths = write_figures(
            args.run_dir,
            args.out,
            gif=not args.no_gif,
            agent=args.agent,
            snapshot_times_s=times,
            trail_s=args.trail_s,
            max_frames=args.max_frames,
            sensing_circles=args.sensing,
            pngs=not args.no_png,
            workers=args.workers,
        )
    except FiguresError as exc:
        log.error("%s", exc)
        return 2
    for p in paths:
        print(p)
    log.info("%d figures in %.2f s", len(paths), time.perf_counter() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
