"""The latest accepted goal, on disk: a restarted service resumes it (issue 13.6b).

One small JSON file per vehicle under ``state.dir`` (``<dir>/<fleet>.<id>.goal.json``)::

    {"schema_version": 1, "fleet": F, "id": ID, "north_m": N, "east_m": E,
     "config_goal_m": [N0, E0], "accepted_at_s": UNIX time}

Written atomically (a temporary file in the same directory, flushed and fsync'ed, then
``os.replace``, then the directory fsync'ed): a crash leaves the old file or the new one, never
half of one. ``config_goal_m`` is the config's goal when the goal was accepted: a service
started with a different config goal takes the config's (the operator changed the plan) and
says so. A file that cannot be read, parsed or written is a logged, counted degradation
(``state_error``, flag ``state_failed``), never a crash: the vehicle flies its config goal.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import GuidanceError

SCHEMA_VERSION = 1
MAX_BYTES = 4096


class GoalStoreError(GuidanceError, OSError):
    """The goal file cannot be read, parsed or written; the text names the file and why."""


@dataclass(frozen=True)
class SavedGoal:
    goal_m: tuple[float, float]
    config_goal_m: tuple[float, float]
    accepted_at_s: float


class GoalStore:
    def __init__(self, directory: str | Path, fleet: str, vehicle_id: str) -> None:
        self.fleet, self.id = fleet, vehicle_id
        self.path = Path(directory) / f"{fleet}.{vehicle_id}.goal.json"

    def load(self) -> SavedGoal | None:
        """The saved goal, None if there is no file; GoalStoreError if it is unusable."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            raise GoalStoreError(f"{self.path}: cannot be read ({exc})") from None
        if len(raw) > MAX_BYTES:
            raise GoalStoreError(f"{self.path}: {len(raw)} bytes, at most {MAX_BYTES}")
        try:
            d = json.loads(raw)
            ok = (
                isinstance(d, dict)
                and d.get("schema_version") == SCHEMA_VERSION
                and d.get("fleet") == self.fleet
                and d.get("id") == self.id
            )
            if not ok:
                raise ValueError("not this vehicle's goal file (schema_version, fleet, id)")
            vals = [d["north_m"], d["east_m"], *d["config_goal_m"], d["accepted_at_s"]]
            if len(vals) != 5 or any(isinstance(v, bool) or not isinstance(v, (int, float))
                                     or not math.isfinite(v) for v in vals):  # fmt: skip
                raise ValueError("north_m, east_m, config_goal_m[2], accepted_at_s: finite numbers")
        except (ValueError, KeyError, TypeError) as exc:
            raise GoalStoreError(f"{self.path}: {exc}") from None
        n, e, cn, ce, t = (float(v) for v in vals)
        return SavedGoal((n, e), (cn, ce), t)

    def save(self, goal_m: tuple[float, float], config_goal_m: tuple[float, float],
             accepted_at_s: float) -> None:  # fmt: skip
        """Write atomically; GoalStoreError naming the file if it cannot."""
        doc = {
            "schema_version": SCHEMA_VERSION, "fleet": self.fleet, "id": self.id,
            "north_m": goal_m[0], "east_m": goal_m[1], "config_goal_m": list(config_goal_m),
            "accepted_at_s": accepted_at_s,
        }  # fmt: skip
        data = (json.dumps(doc, allow_nan=False) + "\n").encode()
        tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        except (OSError, ValueError) as exc:
            try:
                tmp.unlink(missing_ok=True)
            except OSError:
                pass
            raise GoalStoreError(f"{self.path}: cannot be written ({exc})") from None
