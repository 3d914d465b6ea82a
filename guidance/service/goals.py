"""The goal rules, once: the service (goal queries) and ``fts-goal`` (before sending) call
``check_goal``. Pure: no sockets, no clock.

A goal (north, east) [m, fleet frame] is refused when it is not finite or lies outside the
fleet's geofence (hard rules). Assumption 3 (goals pairwise >= 2 R_c apart, against the others'
goals) is soft: a warning, or a refusal when the caller is strict (the service:
``fleet.strict_goal_spacing``; fts-goal: ``--strict``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from .config import Geofence

Goal = tuple[float, float]
HardRule = Literal["finite", "geofence"]


def goal_spacing_problems(goal_m: Goal, others: Mapping[str, Goal], R_c: float) -> list[str]:
    """Assumption 3: goals pairwise >= 2 R_c apart. Returns one text per violation."""
    out = []
    for vid, (n, e) in sorted(others.items()):
        d = math.hypot(goal_m[0] - n, goal_m[1] - e)
        if d < 2.0 * R_c:
            out.append(
                f"goal is {d:.1f} m from {vid}'s goal, Assumption 3 wants >= 2 R_c = {2 * R_c:g} m"
            )
    return out


@dataclass(frozen=True)
class GoalCheck:
    """What the rules say of one goal. ``broken``: the hard rule it breaks (then ``problems``
    holds that one text), None: finite and inside the geofence (then ``problems`` holds the
    Assumption 3 texts, if any)."""

    broken: HardRule | None
    problems: tuple[str, ...]

    def accepted(self, strict_spacing: bool) -> bool:
        return self.broken is None and not (strict_spacing and self.problems)

    def reason(self, strict_spacing: bool) -> str:
        """The refusal's reason, or ``ok`` / ``warning: ...`` for an accepted goal."""
        text = "; ".join(self.problems)
        if not self.accepted(strict_spacing):
            return text
        return f"warning: {text}" if text else "ok"


def check_goal(
    goal_m: Goal, others: Mapping[str, Goal], geofence: Geofence, R_c: float
) -> GoalCheck:
    """The rules for ``goal_m`` given the other vehicles' goals ``others`` (id -> goal)."""
    n, e = goal_m
    if not (math.isfinite(n) and math.isfinite(e)):
        return GoalCheck("finite", (f"goal ({n}, {e}) is not finite",))
    if not geofence.contains(n, e):
        g = geofence
        return GoalCheck(
            "geofence",
            (
                f"goal ({n:g}, {e:g}) is outside the geofence north [{g.north_min_m:g}, "
                f"{g.north_max_m:g}] east [{g.east_min_m:g}, {g.east_max_m:g}]",
            ),
        )
    return GoalCheck(None, tuple(goal_spacing_problems(goal_m, others, R_c)))
