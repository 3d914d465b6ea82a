"""``fts-goal``: set the goal of one vehicle or many, and wait for each acknowledgement.

    fts-goal --swarm runs/demo --vehicle a0 --goal 120 -40 [--vehicle a1 --goal -80 150 ...]
    fts-goal --config FLEET.yaml --zenoh tcp/127.0.0.1:7447 --file goals.yaml [--strict]

Goals are (north, east) [m] in the fleet frame. ``goals.yaml``::

    goals:
      a0: [120.0, -40.0]
      a1: [-80.0, 150.0]

Checked here before anything is sent, with the service's own rules (``guidance.service.goals``):
finite numbers, a known vehicle, inside the fleet's geofence, and Assumption 3 (goals pairwise >= 2 R_c apart, against the other new goals and the
goals the other vehicles report now): a warning, or a refusal with ``--strict``. Each goal is
then sent (``--no-check``: sent even if a local check fails) to the vehicle's goal queryable (``fts/<fleet>/goal/<id>``) and its reply printed;
the service checks again (its own config decides strictness there).

Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 every goal accepted, 6 some goal
refused (here or by its service, the reason is printed), 3 some vehicle did not answer within
``--timeout``, 2 bad input (NaN, unknown vehicle, malformed file, no fleet).
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import yaml

from guidance.exitcodes import ExitCode
from guidance.service.bus import Bus
from guidance.service.goals import Goal, GoalCheck, check_goal
from guidance.wire import goal_key

from .common import (
    EXIT_BAD_INPUT,
    FleetView,
    ToolError,
    ToolParser,
    add_fleet_args,
    fleet_from_args,
    fleet_status,
    open_bus,
    query_json,
)

log = logging.getLogger(__name__)

EXIT_OK, EXIT_REFUSED, EXIT_NO_ANSWER = ExitCode.OK, ExitCode.REFUSED, ExitCode.UNREACHABLE


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise ToolError(f"{text!r} is not a number") from None


def goals_from_args(vehicles: Sequence[str], goals: Sequence[Sequence[str]]) -> dict[str, Goal]:
    if len(vehicles) != len(goals):
        raise ToolError(
            f"{len(vehicles)} --vehicle but {len(goals)} --goal: give one --goal N E per --vehicle"
        )
    out: dict[str, Goal] = {}
    for vid, (n, e) in zip(vehicles, goals, strict=True):
        if vid in out:
            raise ToolError(f"vehicle {vid!r} is given twice")
        out[vid] = (_number(n), _number(e))
    return out


def goals_from_file(path: str | Path) -> dict[str, Goal]:
    p = Path(path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise ToolError(f"{p}: cannot read ({exc})") from None
    except yaml.YAMLError as exc:
        raise ToolError(f"{p}: not YAML ({exc})") from None
    if not isinstance(data, dict) or set(data) != {"goals"} or not isinstance(data["goals"], dict):
        raise ToolError(f"{p}: expected one key 'goals' mapping vehicle id -> [north_m, east_m]")
    out: dict[str, Goal] = {}
    for vid, g in data["goals"].items():
        ok = (
            isinstance(g, list)
            and len(g) == 2
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in g)
        )
        if not ok:
            raise ToolError(f"{p}: goals.{vid}: expected [north_m, east_m], got {g!r}")
        out[str(vid)] = (float(g[0]), float(g[1]))
    if not out:
        raise ToolError(f"{p}: no goals")
    return out


def check_goals(
    fleet: FleetView, goals: dict[str, Goal], current: dict[str, Goal]
) -> dict[str, GoalCheck]:
    """Per vehicle, the service's own rules (``guidance.service.goals``) against the other new
    goals and the others' current goals. A goal that is not finite is bad input (ToolError)."""
    cfg = fleet.cfg
    out: dict[str, GoalCheck] = {}
    for vid, goal in goals.items():
        fleet.check_vehicle(vid)
        others = {k: v for k, v in current.items() if k != vid and k not in goals}
        others.update({k: v for k, v in goals.items() if k != vid})
        check = check_goal(goal, others, cfg.fleet.geofence, cfg.law.R_c)
        if check.broken == "finite":
            raise ToolError(f"{vid}: {check.reason(strict_spacing=True)}")
        out[vid] = check
    return out


def _parser() -> ToolParser:
    p = ToolParser(
        prog="fts-goal", description="Set goals (north, east) [m] and wait for the acks."
    )
    add_fleet_args(p)
    p.add_argument("--vehicle", action="append", default=[], help="vehicle id (repeat)")
    p.add_argument(
        "--goal", action="append", default=[], nargs=2, metavar=("N", "E"), help="goal [m]"
    )
    p.add_argument("--file", help="YAML file: goals: {id: [north_m, east_m], ...}")
    p.add_argument("--strict", action="store_true", help="refuse goals that break Assumption 3")
    p.add_argument(
        "--no-check",
        action="store_true",
        help="send even what fails the local checks (the service decides)",
    )
    p.add_argument("--timeout", type=float, default=3.0, help="wait per ack [s] (default 3)")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        if args.file and (args.vehicle or args.goal):
            raise ToolError("give either --file or --vehicle/--goal pairs, not both")
        if args.file:
            goals = goals_from_file(args.file)
        elif args.vehicle or args.goal:
            goals = goals_from_args(args.vehicle, args.goal)
        else:
            raise ToolError("no goal given: --vehicle ID --goal N E (repeat) or --file goals.yaml")
        if not (math.isfinite(args.timeout) and args.timeout > 0):
            raise ToolError(f"--timeout {args.timeout}: must be > 0")
        fleet = fleet_from_args(args)
        for vid in goals:
            fleet.check_vehicle(vid)
        bus = open_bus(fleet.zenoh)
    except ToolError as exc:
        print(f"fts-goal: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        return _send(bus, fleet, goals, args.strict, args.timeout, not args.no_check)
    except ToolError as exc:
        print(f"fts-goal: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    finally:
        bus.close()


def _current_goals(bus: Bus, fleet: FleetView, timeout_s: float) -> dict[str, Goal]:
    cur = {v.id: v.goal_m for v in fleet.cfg.vehicles}
    for vid, st in fleet_status(bus, fleet.name, min(timeout_s, 1.0)).items():
        g = st.get("goal") or {}
        try:
            cur[vid] = (float(g["north_m"]), float(g["east_m"]))
        except (KeyError, TypeError, ValueError):
            continue
    return cur


def _send(
    bus: Bus, fleet: FleetView, goals: dict[str, Goal], strict: bool, timeout_s: float, check: bool
) -> int:
    checks = check_goals(fleet, goals, _current_goals(bus, fleet, timeout_s))
    refused = no_answer = 0
    for vid, (n, e) in goals.items():
        verdict = checks[vid]
        if check and not verdict.accepted(strict):
            refused += 1
            print(f"{vid}: refused (not sent): {verdict.reason(strict)}")
            continue
        for p in verdict.problems:
            print(f"{vid}: warning: {p}", file=sys.stderr)
        replies = query_json(
            bus, goal_key(fleet.name, vid), {"north_m": n, "east_m": e}, timeout_s, retry=True
        )
        if not replies:
            no_answer += 1
            print(f"{vid}: no answer within {timeout_s:g} s (is its fts-guidance running?)")
            continue
        reply = replies[0]
        reason = str(reply.get("reason", ""))
        if reply.get("accepted") is True:
            print(f"{vid}: accepted goal ({n:g}, {e:g}): {reason}")
        else:
            refused += 1
            print(f"{vid}: refused by the service: {reason}")
    if no_answer:
        return EXIT_NO_ANSWER
    return EXIT_REFUSED if refused else EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
