"""Per-run record: one CSV row per control tick (header names carry units and frames).

Columns: t_s (autopilot boot clock), wall_s (UNIX), y_n_m, y_e_m (measured, fleet frame),
rhat_n_m, rhat_e_m, uhat_n_mps, uhat_e_mps (estimate), uid_n_mps, uid_e_mps (desired velocity,
eq. 22), vsp_n_mps, vsp_e_mps, asp_n_mps2, asp_e_mps2 (setpoint, fleet frame), vsp_d_mps,
n_neighbours, flags, active. ``load`` returns the columns as numpy arrays.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from .controller import TickResult

COLUMNS = (
    "t_s", "wall_s", "y_n_m", "y_e_m", "rhat_n_m", "rhat_e_m", "uhat_n_mps", "uhat_e_mps",
    "uid_n_mps", "uid_e_mps", "vsp_n_mps", "vsp_e_mps", "asp_n_mps2", "asp_e_mps2", "vsp_d_mps",
    "n_neighbours", "flags", "active",
)  # fmt: skip


class RunRecord:
    def __init__(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self._f: TextIO = path.open("w", newline="", encoding="utf-8")
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)

    def write(self, r: TickResult, wall_s: float, active: bool) -> None:
        self._w.writerow(
            (
                f"{r.t_s:.3f}", f"{wall_s:.3f}",
                *(f"{x:.4f}" for x in (*r.y_m, *r.r_hat_m, *r.u_hat_mps, *r.u_id_mps)),
                *(f"{x:.4f}" for x in (*r.vel_sp_mps, *r.acc_sp_mps2, r.setpoint.vel_ned_mps[2])),
                r.n_neighbours, r.flags, int(active),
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
