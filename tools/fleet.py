"""``fts-fleet``: the fleet at a glance, from every service's status queryable.

    fts-fleet --swarm runs/demo                 live table, redrawn twice a second (Ctrl-C quits)
    fts-fleet --config FLEET.yaml --zenoh tcp/127.0.0.1:7447
    fts-fleet --swarm runs/demo --once --json   one JSON document: a list of status objects

Columns: id, autopilot, mode, armed, active, position (north, east, altitude) [m, fleet frame],
goal [m], distance to goal [m], nearest neighbour (id @ distance) [m], link ages [s] (autopilot
heartbeat, position sample, oldest neighbour), flags. A vehicle of the config that does not
answer is shown as ``no answer``.

Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 ok (with ``--once``: every vehicle
answered), 3 some vehicle did not answer (``--once``), 2 bad input (no fleet, unknown file,
malformed config).
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from collections.abc import Sequence
from typing import Any

from guidance.exitcodes import ExitCode
from guidance.service.bus import Bus

from .common import (
    EXIT_BAD_INPUT,
    ToolError,
    ToolParser,
    add_fleet_args,
    fleet_from_args,
    fleet_status,
    fmt,
    open_bus,
)

log = logging.getLogger(__name__)

EXIT_OK, EXIT_MISSING = ExitCode.OK, ExitCode.UNREACHABLE
HEADER = (
    f"{'id':<6} {'autopilot':<9} {'mode':<9} {'armed':<5} {'act':<3} "
    f"{'north':>7} {'east':>7} {'alt':>5}  {'goal (N, E)':<15} {'to goal':>7}  "
    f"{'nearest':<14} {'hb':>4} {'pos':>4} {'nbr':>4}  flags"
)


def _pos(st: dict[str, Any]) -> tuple[Any, Any, Any]:
    p = st.get("position") or {}
    down = p.get("down_m")
    return p.get("north_m"), p.get("east_m"), None if down is None else -down


def row(vid: str, st: dict[str, Any] | None) -> str:
    """One line of the table for vehicle ``vid`` (``st``: its status JSON, None: no answer)."""
    if st is None:
        return f"{vid:<6} no answer"
    n, e, alt = _pos(st)
    g = st.get("goal") or {}
    goal = f"({fmt(g.get('north_m'), '.0f')}, {fmt(g.get('east_m'), '.0f')})"
    near = st.get("nearest_neighbour")
    nearest = f"{near['id']}@{fmt(near.get('distance_m'), '.0f')}" if near else "-"
    ages = st.get("link_age_s") or {}
    nbr_ages = [a for a in (ages.get("neighbours") or {}).values() if isinstance(a, int | float)]
    nbr = max(nbr_ages) if nbr_ages else None
    flags = ",".join(st.get("flags") or [])
    return (
        f"{vid:<6} {st.get('autopilot') or '-':<9} {st.get('mode') or '-':<9} "
        f"{'yes' if st.get('armed') else 'no':<5} {'on' if st.get('active') else '-':<3} "
        f"{fmt(n):>7} {fmt(e):>7} {fmt(alt):>5}  {goal:<15} "
        f"{fmt(st.get('distance_to_goal_m')):>7}  {nearest:<14} "
        f"{fmt(ages.get('heartbeat')):>4} {fmt(ages.get('position')):>4} {fmt(nbr):>4}  {flags}"
    )


def render_table(ids: Sequence[str], status: dict[str, dict[str, Any]], title: str = "") -> str:
    """The table as text: configured vehicles first (in config order), then any others."""
    lines = [title] if title else []
    lines.append(HEADER)
    extra = sorted(set(status) - set(ids))
    for vid in [*ids, *extra]:
        lines.append(row(vid, status.get(vid)))
    return "\n".join(lines)


def _parser() -> ToolParser:
    p = ToolParser(prog="fts-fleet", description="Live table of the fleet (status queryables).")
    add_fleet_args(p)
    p.add_argument("--once", action="store_true", help="query once and exit")
    p.add_argument("--json", action="store_true", help="with --once: a JSON list of statuses")
    p.add_argument("--rate-hz", type=float, default=2.0, help="redraw rate (default 2 Hz)")
    p.add_argument("--timeout", type=float, default=1.0, help="query timeout [s] (default 1)")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    if not (args.rate_hz > 0.0 and args.timeout > 0.0):
        print("fts-fleet: --rate-hz and --timeout must be > 0", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        fleet = fleet_from_args(args)
        bus = open_bus(fleet.zenoh)
    except ToolError as exc:
        print(f"fts-fleet: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        if args.once:
            return _once(bus, fleet.name, fleet.ids, args.json, args.timeout)
        return _live(bus, fleet.name, fleet.ids, args.rate_hz, args.timeout)
    finally:
        bus.close()


def _once(bus: Bus, name: str, ids: list[str], as_json: bool, timeout_s: float) -> int:
    # A vehicle that is still starting may miss one query: ask again until all answered.
    deadline = time.monotonic() + timeout_s
    status = fleet_status(bus, name, timeout_s)
    while set(ids) - set(status) and time.monotonic() < deadline:
        status.update(fleet_status(bus, name, max(0.1, deadline - time.monotonic())))
    missing = [v for v in ids if v not in status]
    if as_json:
        ordered = [status[v] for v in ids if v in status] + [
            status[v] for v in sorted(set(status) - set(ids))
        ]
        print(json.dumps(ordered, indent=2, allow_nan=False, default=str))
    else:
        print(render_table(ids, status))
    if missing:
        print(f"fts-fleet: no answer from {', '.join(missing)}", file=sys.stderr)
        return EXIT_MISSING
    return EXIT_OK


def _live(bus: Bus, name: str, ids: list[str], rate_hz: float, timeout_s: float) -> int:
    stop = threading.Event()
    period = 1.0 / rate_hz
    tty = sys.stdout.isatty()
    next_t = time.monotonic()
    try:
        while not stop.is_set():
            status = fleet_status(bus, name, min(timeout_s, period))
            stamp = time.strftime("%H:%M:%S")
            answered = sum(v in status for v in ids)
            text = render_table(
                ids,
                status,
                f"fleet {name}  {stamp}  {answered}/{len(ids)} answering  (Ctrl-C quits)",
            )
            if tty:
                sys.stdout.write("\x1b[H\x1b[2J" + text + "\n")  # home + clear, then redraw
            else:
                sys.stdout.write(text + "\n\n")
            sys.stdout.flush()
            next_t += period  # deadline scheduling: the rate does not drift with query time
            stop.wait(max(0.0, next_t - time.monotonic()))
    except KeyboardInterrupt:
        pass
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
