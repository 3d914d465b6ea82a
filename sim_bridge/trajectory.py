"""The trajectory record: one type, one file format, for every run (batch, fts-sim, fts-swarm,
the service's per-tick journals), read by ``sim_bridge.figures``.

``Trajectory.save(DIR)`` writes ``DIR/trajectories.npz`` atomically (temporary file, then
``os.replace``); ``Trajectory.load(DIR or FILE)`` checks ``schema_version`` first and raises
``TrajectoryError`` naming the file, the version found and the one expected, then checks every
array's shape. Required fields must be present; optional fields are ``None`` when the source has
no such data (fts-sim alone has no estimates; the batch simulator no autopilot modes) and are
simply absent from the file: the reader never substitutes anything for a missing key.

Writers: ``sim_bridge.batch.save_run`` (source ``fts-scenario``), ``sim_bridge.mavsim.server``
(``fts-sim``: ground truth only), ``tools.swarm`` (``fts-swarm``: fts-sim's truth merged with the
services' journals, ``merge_journals``), ``sim_bridge.journals`` (``fts-guidance``: journals
alone, measured positions, for flights without a simulator).

The minimum separation is computed in one place, ``pair_minima`` (with ``min_separation`` over
every pair of a recorded array); the batch simulator calls it at every plant step too.

Imports numpy, numba (for that kernel: the batch simulator calls it at every plant step, where
numpy's per-call overhead cost it twice its wall time) and the standard library only, nothing of
the simulator, so the service can use it (it has numba already, for the law).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]
B = NDArray[np.bool_]

SCHEMA_VERSION = 2  # 2: per-record float arrays stored as float32 (1: float64), see ``save``
READABLE_VERSIONS = (1, 2)
# Kept float64 on disk in every version: exact times, separations compared with d_m, and the
# small per-agent arrays.
_EXACT = ("t_s", "min_sep_m", "goals_m", "starts_m", "home_ne_m")
FILE_NAME = "trajectories.npz"
SOURCES = ("fts-scenario", "fts-sim", "fts-swarm", "fts-guidance")


class TrajectoryError(ValueError):
    """A trajectory record that cannot be read or written as given (names the file and key)."""


# ------------------------------------------------------------------------------ separation


@njit(cache=True)
def _pair_minima(
    pos_a: F64, pos_b: F64, ii: I64, jj: I64, within_m: float, aa: F64, ab: F64
) -> None:  # pragma: no cover (compiled)
    n = pos_a.shape[1]
    for s in range(pos_a.shape[0]):
        best_aa = math.inf
        best_ab = math.inf
        for k in range(ii.shape[0]):
            i, j = ii[k], jj[k]
            if j < n:
                d = math.hypot(pos_a[s, i, 0] - pos_a[s, j, 0], pos_a[s, i, 1] - pos_a[s, j, 1])
                if d <= within_m and d < best_aa:
                    best_aa = d
            else:
                b = j - n
                d = math.hypot(pos_a[s, i, 0] - pos_b[s, b, 0], pos_a[s, i, 1] - pos_b[s, b, 1])
                if d <= within_m and d < best_ab:
                    best_ab = d
        aa[s] = best_aa
        ab[s] = best_ab


def pair_minima(
    pos_a_m: F64, pos_b_m: F64, ii: I64, jj: I64, within_m: float = math.inf
) -> tuple[F64, F64]:
    """THE minimum-separation computation. Positions (S, N, 2) class A and (S, M, 2) class B at S
    instants; pairs (agent ii[k], body jj[k]) where bodies 0..N-1 are class-A agents and
    N..N+M-1 class-B bodies. Returns per instant (S,) the smallest true distance [m] over the
    listed pairs no farther apart than ``within_m``: (class A - class A, class A - class B); inf
    where there is none. A numba loop: the batch simulator calls it at every plant step."""
    s = pos_a_m.shape[0]
    aa = np.empty(s)
    ab = np.empty(s)
    _pair_minima(pos_a_m, pos_b_m, ii, jj, float(within_m), aa, ab)  # any layout, no copies
    return aa, ab


def all_pairs(n: int, m: int) -> tuple[I64, I64]:
    """Every pair involving a class-A agent: (i, j) with i < j < n, then (i, n + b)."""
    iu, ju = np.triu_indices(n, 1)
    ib, jb = np.meshgrid(np.arange(n), np.arange(n, n + m), indexing="ij")
    ii = np.concatenate([iu, ib.reshape(-1)]).astype(np.int64)
    jj = np.concatenate([ju, jb.reshape(-1)]).astype(np.int64)
    return ii, jj


def min_separation(pos_a_m: F64, pos_b_m: F64, within_m: float = math.inf) -> tuple[F64, F64]:
    """``pair_minima`` over every pair involving a class-A agent at each recorded sample:
    (T, N, 2), (T, M, 2) -> (T,) among class A, (T,) class A to class B."""
    ii, jj = all_pairs(pos_a_m.shape[1], pos_b_m.shape[1])
    return pair_minima(pos_a_m, pos_b_m, ii, jj, within_m)


# ---------------------------------------------------------------------------------- record

# name -> (kind, shape in terms of T, N, M); kind: "f" float64, "i" int64, "b" bool
_REQUIRED: dict[str, tuple[str, tuple[str, ...]]] = {
    "t_s": ("f", ("T",)),
    "pos_a_m": ("f", ("T", "N", "2")),
    "pos_b_m": ("f", ("T", "M", "2")),
    "min_sep_m": ("f", ("T",)),
    "goals_m": ("f", ("N", "2")),
}
_OPTIONAL: dict[str, tuple[str, tuple[str, ...]]] = {
    "r_hat_m": ("f", ("T", "N", "2")),
    "u_hat_mps": ("f", ("T", "N", "2")),
    "u_true_mps": ("f", ("T", "N", "2")),
    "u_id_mps": ("f", ("T", "N", "2")),
    "accel_mps2": ("f", ("T", "N", "2")),
    "speed_mps": ("f", ("T", "N")),
    "wind_goal_dev_mps": ("f", ("T", "N")),
    "flags": ("i", ("T", "N")),
    "vel_a_mps": ("f", ("T", "N", "2")),
    "down_a_m": ("f", ("T", "N")),
    "armed": ("b", ("T", "N")),
    "custom_mode": ("i", ("T", "N")),
    "starts_m": ("f", ("N", "2")),
    "home_ne_m": ("f", ("N", "2")),
}
_SCALARS = ("d_m", "d_s", "R_c", "Delta_e")


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A recorded run. Frame: fleet (north, east) [m]; T records, N class-A agents, M class-B.

    Required:
      source: who wrote it, one of SOURCES.
      t_s (T,): time [s]; simulation time (fts-scenario, fts-sim, fts-swarm: fts-sim's clock,
        which is also the autopilot boot clock it sends), or seconds since the first common
        wall-clock instant (fts-guidance journals merged without a simulator).
      pos_a_m (T, N, 2): class-A positions; ground truth when ``positions_true``, else the
        positions the services measured.
      pos_b_m (T, M, 2): class-B positions (true).
      min_sep_m (T,): smallest distance [m] between a class-A agent and any other body, over the
        pairs within R_c, since the previous record (the batch simulator also looks between
        records, at every plant step); inf: no pair within R_c then.
      goals_m (N, 2); agent_ids (N,), obstacle_ids (M,).
      d_m, d_s, R_c, Delta_e [m]: the law's bounds (NaN: not known to the writer).
      positions_true: pos_a_m is ground truth (a simulator's), not measurement.
    Optional (None: the source records none):
      r_hat_m, u_hat_mps (T, N, 2): the observer's estimates (eq. 18).
      u_true_mps (T, N, 2): the plant's u (eq. 1: air-relative for the paper plant).
      u_id_mps (T, N, 2): desired velocity (eq. 22); accel_mps2 (T, N, 2): command (eq. 27).
      speed_mps (T, N): s_i; wind_goal_dev_mps (T, N): |w(r_gi, t) - w_av| [m/s].
      flags (T, N): the service's per-tick flags (guidance.law FLAG_NAMES + service bits).
      vel_a_mps (T, N, 2): true ground velocity; down_a_m (T, N): true down [m];
      armed (T, N), custom_mode (T, N): the simulated autopilots' state.
      starts_m, home_ne_m (N, 2): start positions, each vehicle's LOCAL_NED origin.
    NaN in an optional array of a merged record: no sample of that vehicle at that record.
    """

    source: str
    t_s: F64
    pos_a_m: F64
    pos_b_m: F64
    min_sep_m: F64
    goals_m: F64
    agent_ids: tuple[str, ...]
    obstacle_ids: tuple[str, ...]
    d_m: float
    d_s: float
    R_c: float
    Delta_e: float
    positions_true: bool = True
    r_hat_m: F64 | None = None
    u_hat_mps: F64 | None = None
    u_true_mps: F64 | None = None
    u_id_mps: F64 | None = None
    accel_mps2: F64 | None = None
    speed_mps: F64 | None = None
    wind_goal_dev_mps: F64 | None = None
    flags: I64 | None = None
    vel_a_mps: F64 | None = None
    down_a_m: F64 | None = None
    armed: B | None = None
    custom_mode: I64 | None = None
    starts_m: F64 | None = None
    home_ne_m: F64 | None = None

    def __post_init__(self) -> None:
        self.validate("Trajectory")

    @property
    def n_t(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def n_a(self) -> int:
        return int(self.pos_a_m.shape[1])

    @property
    def n_b(self) -> int:
        return int(self.pos_b_m.shape[1])

    def validate(self, where: str) -> None:
        if self.source not in SOURCES:
            raise TrajectoryError(f"{where}: source {self.source!r}: expected one of {SOURCES}")
        if self.pos_a_m.ndim != 3 or self.pos_a_m.shape[2] != 2:
            raise TrajectoryError(
                f"{where}: pos_a_m has shape {self.pos_a_m.shape}, expected (T, N, 2)"
            )
        if self.pos_b_m.ndim != 3 or self.pos_b_m.shape[2] != 2:
            raise TrajectoryError(
                f"{where}: pos_b_m has shape {self.pos_b_m.shape}, expected (T, M, 2)"
            )
        dims = {"T": self.pos_a_m.shape[0], "N": self.pos_a_m.shape[1], "M": self.pos_b_m.shape[1]}
        dims["2"] = 2
        for name, (_, shape) in {**_REQUIRED, **_OPTIONAL}.items():
            a = getattr(self, name)
            if a is None:
                if name in _REQUIRED:
                    raise TrajectoryError(f"{where}: {name} is required")
                continue
            want = tuple(dims[s] for s in shape)
            if a.shape != want:
                sym = "(" + ", ".join(shape) + ")"
                raise TrajectoryError(
                    f"{where}: {name} has shape {a.shape}, expected {want} {sym} "
                    f"(T={dims['T']} records, N={dims['N']} class A, M={dims['M']} class B)"
                )
        if len(self.agent_ids) != dims["N"] or len(self.obstacle_ids) != dims["M"]:
            raise TrajectoryError(
                f"{where}: {len(self.agent_ids)} agent_ids and {len(self.obstacle_ids)} "
                f"obstacle_ids for N={dims['N']}, M={dims['M']}"
            )

    def with_(self, **changes: Any) -> Trajectory:
        """A copy with some fields replaced (validated again)."""
        return replace(self, **changes)

    # -- file
    def save(self, out: str | Path, compress: bool = False) -> Path:
        """Write ``out/trajectories.npz`` (``out`` a directory) or ``out`` (a ``.npz`` path),
        atomically; returns the file's path.

        Schema 2: the per-record float arrays (positions, estimates, commands, ...) are stored
        as float32 (7 significant digits: 0.1 mm at 1 km), the times, separations and
        per-agent arrays (``_EXACT``) as float64; ``load`` returns float64 either way and reads
        schema 1 (all float64) too. Uncompressed unless ``compress`` (smaller, ~10x slower)."""
        p = _file(out)
        p.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = {
            "schema_version": np.array(SCHEMA_VERSION, np.int64),
            "source": np.array(self.source),
            "positions_true": np.array(self.positions_true),
            "agent_ids": np.array(self.agent_ids, dtype=str).reshape(-1),
            "obstacle_ids": np.array(self.obstacle_ids, dtype=str).reshape(-1),
        }
        for k in _SCALARS:
            arrays[k] = np.array(float(getattr(self, k)))
        for name in (*_REQUIRED, *_OPTIONAL):
            a = getattr(self, name)
            if a is not None:
                kind = {**_REQUIRED, **_OPTIONAL}[name][0]
                if kind == "f" and name not in _EXACT:
                    with np.errstate(over="ignore"):  # beyond 3.4e38 (diverged): inf
                        a = a.astype(np.float32)
                arrays[name] = a
        tmp = p.with_name(p.stem + ".tmp.npz")
        try:
            (np.savez_compressed if compress else np.savez)(tmp, **arrays)
            os.replace(tmp, p)
        finally:
            tmp.unlink(missing_ok=True)
        return p

    @classmethod
    def load(cls, path: str | Path) -> Trajectory:
        """Read a record written by ``save`` (a run directory or the ``.npz`` file)."""
        p = _file(path)
        if not p.is_file():
            raise TrajectoryError(f"{p}: no such file (expected a trajectory record)")
        try:
            z = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise TrajectoryError(f"{p}: not a readable npz ({exc})") from exc
        with z:
            return cls.from_arrays({k: z[k] for k in z.files}, str(p))

    @classmethod
    def from_arrays(cls, z: Mapping[str, Any], where: str) -> Trajectory:
        found = z.get("schema_version")
        version = None if found is None else int(np.asarray(found).reshape(-1)[0])
        if version not in READABLE_VERSIONS:
            raise TrajectoryError(
                f"{where}: trajectory schema_version {version} found, {SCHEMA_VERSION} expected "
                f"(this version reads {', '.join(map(str, READABLE_VERSIONS))}; write it again "
                "with this version's tools)"
            )
        for k in ("source", "positions_true", "agent_ids", "obstacle_ids", *_SCALARS, *_REQUIRED):
            if k not in z:
                raise TrajectoryError(f"{where}: {k} missing (required in schema {version})")
        unknown = sorted(
            set(z) - {"schema_version", "source", "positions_true", "agent_ids", "obstacle_ids"}
            - set(_SCALARS) - set(_REQUIRED) - set(_OPTIONAL)
        )  # fmt: skip
        if unknown:
            raise TrajectoryError(f"{where}: unknown keys {unknown} in schema {version}")
        kw: dict[str, Any] = {
            "source": str(np.asarray(z["source"]).reshape(-1)[0]),
            "positions_true": bool(np.asarray(z["positions_true"]).reshape(-1)[0]),
            "agent_ids": tuple(str(s) for s in np.asarray(z["agent_ids"]).reshape(-1)),
            "obstacle_ids": tuple(str(s) for s in np.asarray(z["obstacle_ids"]).reshape(-1)),
        }
        for k in _SCALARS:
            kw[k] = float(np.asarray(z[k], dtype=np.float64).reshape(-1)[0])
        for name, (kind, _) in {**_REQUIRED, **_OPTIONAL}.items():
            if name in z:
                dtype = {"f": np.float64, "i": np.int64, "b": np.bool_}[kind]
                try:
                    kw[name] = np.asarray(z[name], dtype=dtype)
                except (TypeError, ValueError) as exc:
                    raise TrajectoryError(f"{where}: {name} is not numeric ({exc})") from exc
        traj = cls.__new__(cls)
        for f in fields(cls):
            object.__setattr__(traj, f.name, kw.get(f.name, f.default))
        traj.validate(where)
        return traj


def _file(path: str | Path) -> Path:
    p = Path(path)
    return p if p.suffix == ".npz" else p / FILE_NAME


# ------------------------------------------------------------------------------ merge


@dataclass(frozen=True)
class Journal:
    """One vehicle's per-tick stream (the service's append-only journal, read back as arrays):
    t_s (K,) sample time [s of the autopilot boot clock], wall_s (K,) UNIX time, and per tick
    y_m, r_hat_m, u_hat_mps, u_id_mps, accel_mps2 (K, 2), flags (K,), goal_m (K, 2)."""

    vehicle_id: str
    t_s: F64
    wall_s: F64
    y_m: F64
    r_hat_m: F64
    u_hat_mps: F64
    u_id_mps: F64
    accel_mps2: F64
    flags: I64
    goal_m: F64


def resample(t_grid_s: F64, t_rows_s: F64, rows: F64, hold: bool, max_gap_s: float) -> F64:
    """Journal rows (K, ...) at their sample times onto the record times (T,): linear
    interpolation between the two rows around a record time (``hold``: the last row at or
    before it, a zero-order hold, for commands), only across row gaps <= ``max_gap_s``; NaN
    elsewhere (before the first row, after the last, across a longer gap). Never extrapolates."""
    out = np.full((t_grid_s.size, *rows.shape[1:]), np.nan)
    k = t_rows_s.size
    if k == 0 or t_grid_s.size == 0:
        return out
    j = np.searchsorted(t_rows_s, t_grid_s, side="right") - 1  # last row at or before
    jc = j.clip(0, k - 1)
    if hold:
        ok = (j >= 0) & (t_grid_s - t_rows_s[jc] <= max_gap_s)
        out[ok] = rows[jc[ok]]
        return out
    at_row = (j >= 0) & (t_rows_s[jc] == t_grid_s)
    j1 = (jc + 1).clip(0, k - 1)
    gap = t_rows_s[j1] - t_rows_s[jc]
    ok = (j >= 0) & (j < k - 1) & (gap <= max_gap_s) & (gap > 0.0)
    w = np.where(ok, (t_grid_s - t_rows_s[jc]) / np.where(gap > 0.0, gap, 1.0), 0.0)
    w = w.reshape(-1, *([1] * (rows.ndim - 1)))
    interp = rows[jc] * (1.0 - w) + rows[j1] * w
    out[ok] = interp[ok]
    out[at_row] = rows[jc[at_row]]
    return out


def merge_journals(truth: Trajectory, journals: Mapping[str, Journal]) -> Trajectory:
    """fts-sim's ground truth + each service's journal -> one record (source fts-swarm).

    One time base: fts-sim's simulation time, at its records (the control rate). A journal row
    carries the sample time of the position it was computed from, in the autopilot's boot
    clock; fts-sim stamps its messages with its own simulation time (``boot_ms = 1000 t``,
    truncated to the millisecond) and labels its truth records the same way, so row times and
    record times are on one clock. The services' samples need not fall on the records (the
    position stream starts when a service asks for it), so per record: estimates r_hat, u_hat
    linearly interpolated between the two rows around it; commands u_id, accel and the flags
    held from the last row at or before it (what the autopilot was flying); only across gaps of
    at most 2.5 sample periods (one lost sample), NaN elsewhere (before a service's first tick,
    after its last, a longer outage; flags -1 there). Positions, velocities and separations
    stay the simulator's ground truth."""
    if truth.source != "fts-sim":
        raise TrajectoryError(f"merge_journals: truth from {truth.source!r}, expected 'fts-sim'")
    t, n = truth.n_t, truth.n_a
    arr = {k: np.full((t, n, 2), np.nan) for k in ("r_hat", "u_hat", "u_id", "acc")}
    flags = np.full((t, n), -1, np.int64)  # -1: no tick of this vehicle at this record
    for i, vid in enumerate(truth.agent_ids):
        j = journals.get(vid)
        if j is None or j.t_s.size == 0:
            continue
        order = np.argsort(j.t_s, kind="stable")
        ts = j.t_s[order]
        period = float(np.median(np.diff(ts))) if ts.size > 1 else 0.0
        gap = 2.5 * period
        arr["r_hat"][:, i] = resample(truth.t_s, ts, j.r_hat_m[order], False, gap)
        arr["u_hat"][:, i] = resample(truth.t_s, ts, j.u_hat_mps[order], False, gap)
        arr["u_id"][:, i] = resample(truth.t_s, ts, j.u_id_mps[order], True, gap)
        arr["acc"][:, i] = resample(truth.t_s, ts, j.accel_mps2[order], True, gap)
        f = resample(truth.t_s, ts, j.flags[order].astype(np.float64), True, gap)
        flags[:, i] = np.where(np.isfinite(f), f, -1).astype(np.int64)
    return truth.with_(
        source="fts-swarm",
        r_hat_m=arr["r_hat"],
        u_hat_mps=arr["u_hat"],
        u_id_mps=arr["u_id"],
        accel_mps2=arr["acc"],
        flags=flags,
    )
