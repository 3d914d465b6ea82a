"""The service's per-tick journal, and how it becomes the one trajectory record.

A live service cannot write one atomic file per tick, so it appends to a **journal**: a CSV,
one row per control tick (header names carry units and frames), after a first line naming the
journal schema (``# fts-guidance tick journal, schema 1``). Rows are flushed to the OS at
``records.flush_hz`` (a crash loses at most that much); the file is closed at shutdown. A
journal is never the record the figures read: it is converted into
``sim_bridge.trajectory.Trajectory`` (written atomically, schema-checked) above the service, in
``sim_bridge.journals`` (the service imports nothing of the simulator package):

- fts-swarm merges every vehicle's journal with fts-sim's ground truth on the simulator's
  clock (``sim_bridge.trajectory.merge_journals``);
- ``python -m sim_bridge.journals OUT_DIR runs/service/v0-*.csv ...`` for flights without a
  simulator (real vehicles): the journals alone on a common wall-clock grid (linear
  interpolation), with the *measured* positions (``positions_true = False``).

Columns: t_s (the autopilot's boot clock, of the position sample), wall_s (UNIX), y_n_m, y_e_m
(measured, fleet frame), rhat_n_m, rhat_e_m, uhat_n_mps, uhat_e_mps (estimate), uid_n_mps,
uid_e_mps (desired velocity, eq. 22), vsp_n_mps, vsp_e_mps, asp_n_mps2, asp_e_mps2 (setpoint,
fleet frame), vsp_d_mps, n_neighbours, flags, active, goal_n_m, goal_e_m. ``load`` returns the
columns as numpy arrays.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from .controller import TickResult

JOURNAL_SCHEMA = 1
JOURNAL_MAGIC = "# fts-guidance tick journal, schema "
COLUMNS = (
    "t_s", "wall_s", "y_n_m", "y_e_m", "rhat_n_m", "rhat_e_m", "uhat_n_mps", "uhat_e_mps",
    "uid_n_mps", "uid_e_mps", "vsp_n_mps", "vsp_e_mps", "asp_n_mps2", "asp_e_mps2", "vsp_d_mps",
    "n_neighbours", "flags", "active", "goal_n_m", "goal_e_m",
)  # fmt: skip


class JournalError(ValueError):
    """A journal that cannot be read (names the file and what is wrong)."""


class RunRecord:
    """The append-only journal of one vehicle. Rows written are handed to the OS at most
    1 / ``flush_hz`` later: ``write`` flushes when that is due, and ``poll`` (the service's
    main loop calls it) flushes rows still waiting when the ticks have stopped."""

    def __init__(
        self, path: Path, flush_hz: float = 1.0, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (math.isfinite(flush_hz) and flush_hz > 0.0):
            raise ValueError(f"records.flush_hz = {flush_hz!r}: must be > 0")
        path.parent.mkdir(parents=True, exist_ok=True)
        self.path = path
        self.flush_s = 1.0 / flush_hz
        self._clock = clock
        self._f: TextIO = path.open("w", newline="", encoding="utf-8")
        self._f.write(f"{JOURNAL_MAGIC}{JOURNAL_SCHEMA}\n")
        self._w = csv.writer(self._f)
        self._w.writerow(COLUMNS)
        self._f.flush()
        self._last_flush = clock()
        self._pending = False
        self.flushes = 0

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
        self._pending = True
        self.poll()

    def poll(self) -> None:
        """Flush if rows wait and the last flush is 1 / flush_hz old."""
        if self._pending and self._clock() - self._last_flush >= self.flush_s:
            self.flush()

    def flush(self) -> None:
        if not self._f.closed:
            self._f.flush()
            self.flushes += 1
            self._pending = False
            self._last_flush = self._clock()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()


def load(path: str | Path) -> dict[str, NDArray[np.float64]]:
    """The journal's columns as arrays; JournalError naming the file if it is not one. A last
    row cut short (a service killed mid-write) is dropped, never guessed."""
    p = Path(path)
    text = p.read_text(encoding="utf-8")
    first, _, rest = text.partition("\n")
    if not first.startswith(JOURNAL_MAGIC):
        raise JournalError(f"{p}: not a tick journal (first line {first[:60]!r})")
    found = first[len(JOURNAL_MAGIC) :].strip()
    if found != str(JOURNAL_SCHEMA):
        raise JournalError(f"{p}: journal schema {found} found, {JOURNAL_SCHEMA} expected")
    rows = list(csv.reader(io.StringIO(rest)))
    if not rows or tuple(rows[0]) != COLUMNS:
        raise JournalError(f"{p}: header {rows[0] if rows else None} is not {list(COLUMNS)}")
    body = rows[1:]
    if body and len(body[-1]) != len(COLUMNS):
        body = body[:-1]
    try:
        data = np.array(body, dtype=np.float64).reshape(len(body), len(COLUMNS))
    except ValueError as exc:
        raise JournalError(f"{p}: a row is not {len(COLUMNS)} numbers ({exc})") from exc
    return {name: data[:, i] for i, name in enumerate(COLUMNS)}
