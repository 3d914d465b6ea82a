"""Service journals (``guidance.service.records``) into the one trajectory record.

``read_journal`` reads one vehicle's tick journal as a ``sim_bridge.trajectory.Journal`` (what
fts-swarm merges with fts-sim's ground truth, ``merge_journals``); ``to_run_dir`` puts journals
alone (a flight without a simulator: real vehicles) on one wall-clock grid:

    python -m sim_bridge.journals OUT_DIR runs/service/v0-*.csv runs/service/v1-*.csv
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from guidance.service.records import load

from .trajectory import Journal, Trajectory, min_separation


def read_journal(path: str | Path, vehicle_id: str) -> Journal:
    c = load(path)

    def pair(a: str, b: str) -> NDArray[np.float64]:
        return np.stack([c[a], c[b]], axis=-1)

    return Journal(
        vehicle_id=vehicle_id,
        t_s=c["t_s"],
        wall_s=c["wall_s"],
        y_m=pair("y_n_m", "y_e_m"),
        r_hat_m=pair("rhat_n_m", "rhat_e_m"),
        u_hat_mps=pair("uhat_n_mps", "uhat_e_mps"),
        u_id_mps=pair("uid_n_mps", "uid_e_mps"),
        accel_mps2=pair("asp_n_mps2", "asp_e_mps2"),
        flags=c["flags"].astype(np.int64),
        goal_m=pair("goal_n_m", "goal_e_m"),
    )


def to_run_dir(
    paths: Sequence[str | Path],
    out_dir: str | Path,
    rate_hz: float = 10.0,
    ids: Sequence[str] | None = None,
    d_m: float = math.nan,
    R_c: float = math.nan,
) -> Path:
    """Journals alone (no simulator): onto one wall-clock grid at ``rate_hz`` (linear
    interpolation), measured positions; writes OUT_DIR/trajectories.npz (source fts-guidance).
    Separations: of the measured positions, over pairs within R_c (all pairs if R_c is NaN)."""
    names = list(ids) if ids is not None else [Path(p).stem.split("-")[0] for p in paths]
    js = [read_journal(p, v) for p, v in zip(paths, names, strict=True)]
    if not js or any(len(j.wall_s) < 2 for j in js):
        raise ValueError("every journal needs at least two rows")
    t0 = max(float(j.wall_s[0]) for j in js)
    t1 = min(float(j.wall_s[-1]) for j in js)
    if not t1 > t0:
        raise ValueError("the journals do not overlap in time")
    grid = np.arange(t0, t1, 1.0 / rate_hz)

    def on_grid(get: Callable[[Journal], NDArray[np.float64]]) -> NDArray[np.float64]:
        return np.stack(
            [
                np.stack([np.interp(grid, j.wall_s, get(j)[:, k]) for k in range(2)], axis=-1)
                for j in js
            ],
            axis=1,
        )  # (T, N, 2)

    pos = on_grid(lambda j: j.y_m)
    none_b = np.zeros((len(grid), 0, 2))
    aa, ab = min_separation(pos, none_b, within_m=R_c if math.isfinite(R_c) else math.inf)
    traj = Trajectory(
        source="fts-guidance",
        t_s=grid - t0,
        pos_a_m=pos,
        pos_b_m=none_b,
        min_sep_m=np.minimum(aa, ab),
        goals_m=np.array([j.goal_m[-1] for j in js]),
        agent_ids=tuple(names),
        obstacle_ids=(),
        d_m=d_m,
        d_s=math.nan,
        R_c=R_c,
        Delta_e=math.nan,
        positions_true=False,
        r_hat_m=on_grid(lambda j: j.r_hat_m),
        u_hat_mps=on_grid(lambda j: j.u_hat_mps),
        u_id_mps=on_grid(lambda j: j.u_id_mps),
        accel_mps2=on_grid(lambda j: j.accel_mps2),
    )
    traj.save(out_dir)
    return Path(out_dir)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) < 2:
        print("usage: python -m sim_bridge.journals OUT_DIR JOURNAL.csv ...", file=sys.stderr)
        return 2
    try:
        out = to_run_dir(args[1:], args[0])
    except (OSError, ValueError) as exc:
        print(f"journals: {exc}", file=sys.stderr)
        return 2
    print(out / "trajectories.npz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
