"""Per-run record: one CSV row per control tick (header names carry units and frames).

Columns: t_s (autopilot boot clock), wall_s (UNIX), y_n_m, y_e_m (measured, fleet frame),
rhat_n_m, rhat_e_m, uhat_n_mps, uhat_e_mps (estimate), uid_n_mps, uid_e_mps (desired velocity,
eq. 22), vsp_n_mps, vsp_e_mps, asp_n_mps2, asp_e_mps2 (setpoint, fleet frame), vsp_d_mps,
n_neighbours, flags, active, goal_n_m, goal_e_m. ``load`` returns the columns as numpy arrays.

``to_run_dir`` puts the records of a fleet on one time base (wall clock, linear interpolation)
and writes ``trajectories.npz`` as the batch simulator does (``pos_a_m``, ``r_hat_m``,
``u_hat_mps``, ``u_id_mps``, ``accel_mps2``, ``goals_m``, ``min_sep_m`` ...), so the plotting code
(``python -m sim_bridge.figures OUT_DIR``) draws a live flight like a simulated run:

    python -m guidance.service.records OUT_DIR runs/service/v0-*.csv runs/service/v1-*.csv
"""

from __future__ import annotations

import csv
import io
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from .controller import TickResult

COLUMNS = (
    "t_s", "wall_s", "y_n_m", "y_e_m", "rhat_n_m", "rhat_e_m", "uhat_n_mps", "uhat_e_mps",
    "uid_n_mps", "uid_e_mps", "vsp_n_mps", "vsp_e_mps", "asp_n_mps2", "asp_e_mps2", "vsp_d_mps",
    "n_neighbours", "flags", "active", "goal_n_m", "goal_e_m",
)  # fmt: skip


class RunRecord:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f: TextIO = path.open("w", newline="", encoding="utf-8")
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)

    def write(
        self, r: TickResult, wall_s: float, active: bool, goal_m: tuple[float, float]
    ) -> None:
        self._w.writerow(
            (
                f"{r.t_s:.3f}", f"{wall_s:.3f}",
                *(f"{x:.4f}" for x in (*r.y_m, *r.r_hat_m, *r.u_hat_mps, *r.u_id_mps)),
                *(f"{x:.4f}" for x in (*r.vel_sp_mps, *r.acc_sp_mps2, r.setpoint.vel_ned_mps[2])),
                r.n_neighbours, r.flags, int(active), f"{goal_m[0]:.4f}", f"{goal_m[1]:.4f}",
            )
        )  # fmt: skip

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def load(path: str | Path) -> dict[str, NDArray[np.float64]]:
    text = Path(path).read_text(encoding="utf-8")
    rows = list(csv.reader(io.StringIO(text)))
    header, body = rows[0], rows[1:]
    data = np.array(body, dtype=np.float64).reshape(len(body), len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def to_run_dir(
    paths: Sequence[str | Path],
    out_dir: str | Path,
    rate_hz: float = 10.0,
    ids: Sequence[str] | None = None,
    d_m: float = float("nan"),
) -> Path:
    """Merge per-vehicle records onto one wall-clock grid; write OUT_DIR/trajectories.npz."""
    recs = [load(p) for p in paths]
    if not recs or any(len(r["wall_s"]) < 2 for r in recs):
        raise ValueError("every record needs at least two rows")
    t0 = max(float(r["wall_s"][0]) for r in recs)
    t1 = min(float(r["wall_s"][-1]) for r in recs)
    if not t1 > t0:
        raise ValueError("the records do not overlap in time")
    grid = np.arange(t0, t1, 1.0 / rate_hz)

    def stack(a: str, b: str) -> NDArray[np.float64]:
        cols = [
            np.stack(
                [np.interp(grid, r["wall_s"], r[a]), np.interp(grid, r["wall_s"], r[b])], axis=-1
            )
            for r in recs
        ]
        return np.stack(cols, axis=1)  # (T, N, 2)

    pos = stack("y_n_m", "y_e_m")
    n = pos.shape[1]
    if n > 1:
        iu = np.triu_indices(n, 1)
        min_sep = np.linalg.norm(pos[:, iu[0]] - pos[:, iu[1]], axis=-1).min(axis=1)
    else:
        min_sep = np.full(len(grid), np.nan)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = list(ids) if ids is not None else [Path(p).stem.split("-")[0] for p in paths]
    np.savez_compressed(
        out / "trajectories.npz",
        t_s=grid - t0,
        pos_a_m=pos,
        r_hat_m=stack("rhat_n_m", "rhat_e_m"),
        u_hat_mps=stack("uhat_n_mps", "uhat_e_mps"),
        u_id_mps=stack("uid_n_mps", "uid_e_mps"),
        accel_mps2=stack("asp_n_mps2", "asp_e_mps2"),
        goals_m=np.array([[r["goal_n_m"][-1], r["goal_e_m"][-1]] for r in recs]),
        min_sep_m=min_sep,
        agent_ids=np.array(names, dtype=str),
        d_m=d_m,
    )
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) < 2:
        print("usage: python -m guidance.service.records OUT_DIR RECORD.csv ...", file=sys.stderr)
        return 2
    try:
        out = to_run_dir(args[1:], args[0])
    except (OSError, ValueError) as exc:
        print(f"records: {exc}", file=sys.stderr)
        return 2
    print(out / "trajectories.npz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
