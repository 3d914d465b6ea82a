"""The results store: one SQLite file, ``DIR/results.sqlite`` (stdlib; pandas
``read_sql("select * from scenarios", sqlite3.connect(...))`` and DuckDB's sqlite scanner open it
directly).

Table ``scenarios``: one row per scenario, primary key (spec_hash, idx): the fixed columns below,
then every metric of metrics.json flattened (``result_metrics``: scalars as they are; a nested
mapping as ``key__sub`` columns, e.g. guard_ticks__safety_brake; a list as JSON text plus
``key__max`` / ``key__min`` / ``key__n_null`` for numbers and ``key__n_true`` for booleans). A
metric this code has never heard of becomes a new column (ALTER TABLE): new metrics flow in
without code changes. Table ``campaign``: the spec (text, hash, name).

Every row is committed on its own (WAL journal, synchronous=FULL): a run killed at any point keeps
every finished scenario, and no half row; ``done()`` is what a restart skips.
"""

from __future__ import annotations

import json
import math
import re
import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

FIXED = (
    ("spec_hash", "TEXT NOT NULL"),
    ("idx", "INTEGER NOT NULL"),
    ("seed", "INTEGER NOT NULL"),
    ("family", "TEXT NOT NULL"),
    ("status", "TEXT NOT NULL"),  # ok | violation | not_arrived | exception
    ("failed", "INTEGER NOT NULL"),
    ("accepted", "INTEGER"),  # the scenario passes every check (Assumptions 3, 5; S3-S6)
    ("paper_ok", "INTEGER"),  # the scenario passes the paper's Assumptions 3 and 5
    ("breaks", "TEXT"),  # adversarial: the assumption broken on purpose
    ("break_detected", "INTEGER"),  # ... and whether the check named it (null: invisible)
    ("violations", "TEXT"),  # JSON list of the check's findings
    ("attempts", "INTEGER"),
    ("sep_ratio", "REAL"),  # min_separation_m / d_m (null: no pair ever within R_c)
    ("all_reached", "INTEGER"),
    ("error", "TEXT"),
    ("scenario_file", "TEXT"),  # failures: the replayable scenario YAML, relative to DIR
    ("wall_time_s", "REAL"),  # the task's (generation + run), on its worker
    ("cpu_time_s", "REAL"),  # ... and its CPU time (what a shared machine does not inflate)
    ("worker", "TEXT"),
    ("finished_unix_s", "REAL"),
)
# Columns that differ between two runs of the same campaign (everything else is bit-identical).
NONDETERMINISTIC = frozenset(
    {"wall_time_s", "cpu_time_s", "worker", "finished_unix_s", "m_wall_time_s"}
)
_NAME = re.compile(r"[^A-Za-z0-9_]")


def flatten_metrics(m: Mapping[str, Any], prefix: str = "m_") -> dict[str, Any]:
    """metrics.json -> flat columns (see the module docstring)."""
    out: dict[str, Any] = {}
    for key, v in m.items():
        col = _NAME.sub("_", f"{prefix}{key}")
        if isinstance(v, Mapping):
            out.update(flatten_metrics(v, f"{col}__"))
        elif isinstance(v, (list, tuple)):
            out[col] = json.dumps(v, allow_nan=False)  # a NaN is an error, never stored
            if v and all(isinstance(x, bool) for x in v):
                out[f"{col}__n_true"] = sum(bool(x) for x in v)
            elif any(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                nums = [float(x) for x in v if isinstance(x, (int, float))]
                out[f"{col}__max"] = max(nums)
                out[f"{col}__min"] = min(nums)
                out[f"{col}__n_null"] = sum(x is None for x in v)
        elif isinstance(v, float) and math.isnan(v):
            raise ValueError(f"metric {key} is NaN")  # an error row, never a stored NaN
        elif isinstance(v, float) and math.isinf(v):
            out[col] = None  # as metrics.json: never measured
        elif isinstance(v, bool):
            out[col] = int(v)
        elif v is None or isinstance(v, (int, float, str)):
            out[col] = v
        else:
            out[col] = json.dumps(v, default=str, allow_nan=False)
    return out


def _sql_type(v: Any) -> str:
    if isinstance(v, bool) or isinstance(v, int):
        return "INTEGER"
    if isinstance(v, float):
        return "REAL"
    return ""  # no declared type: SQLite keeps what it is given (text, null)


class Store:
    """``DIR/results.sqlite``. Use as a context manager (closes the connection)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.db = sqlite3.connect(self.path, timeout=60.0, isolation_level=None)
        self.db.execute("PRAGMA journal_mode=WAL")
        self.db.execute("PRAGMA synchronous=FULL")
        cols = ", ".join(f"{n} {t}" for n, t in FIXED)
        self.db.execute(
            f"CREATE TABLE IF NOT EXISTS scenarios ({cols}, PRIMARY KEY (spec_hash, idx))"
        )
        self.db.execute(
            "CREATE TABLE IF NOT EXISTS campaign (spec_hash TEXT PRIMARY KEY, name TEXT, "
            "spec_path TEXT, spec_text TEXT, created_unix_s REAL)"
        )
        self._columns = self._existing_columns()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.db.close()

    def _existing_columns(self) -> set[str]:
        return {r[1] for r in self.db.execute("PRAGMA table_info(scenarios)")}

    def campaigns(self) -> list[tuple[str, str, str]]:
        """(spec_hash, name, spec_text) of the campaigns in this store."""
        return [
            (str(h), str(n), str(t))
            for h, n, t in self.db.execute("SELECT spec_hash, name, spec_text FROM campaign")
        ]

    def register(
        self, spec_hash: str, name: str, spec_path: str, spec_text: str, now: float
    ) -> None:
        self.db.execute(
            "INSERT OR IGNORE INTO campaign VALUES (?, ?, ?, ?, ?)",
            (spec_hash, name, spec_path, spec_text, now),
        )

    def done(self, spec_hash: str) -> set[int]:
        rows = self.db.execute("SELECT idx FROM scenarios WHERE spec_hash = ?", (spec_hash,))
        return {int(r[0]) for r in rows}

    def add(self, row: Mapping[str, Any]) -> None:
        """Insert one row in its own transaction (a repeated index is an IntegrityError: a
        scenario is never stored twice)."""
        new = [k for k in row if k not in self._columns]
        with self.db:
            self.db.execute("BEGIN IMMEDIATE")
            for k in new:
                if _NAME.search(k):
                    raise ValueError(f"bad column name {k!r}")
                self.db.execute(f'ALTER TABLE scenarios ADD COLUMN "{k}" {_sql_type(row[k])}')
            names = list(row)
            cols = ", ".join(f'"{k}"' for k in names)
            marks = ", ".join("?" for _ in names)
            self.db.execute(
                f"INSERT INTO scenarios ({cols}) VALUES ({marks})", [row[k] for k in names]
            )
        self._columns.update(new)

    def rows(self, spec_hash: str | None = None) -> list[dict[str, Any]]:
        cur = self.db.execute(
            "SELECT * FROM scenarios"
            + (" WHERE spec_hash = ?" if spec_hash else "")
            + " ORDER BY spec_hash, idx",
            (spec_hash,) if spec_hash else (),
        )
        names = [d[0] for d in cur.description]
        return [dict(zip(names, r, strict=True)) for r in cur]


def deterministic(rows: Iterable[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """The rows without the columns that legitimately differ between runs (timing, worker)."""
    return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC} for r in rows]
