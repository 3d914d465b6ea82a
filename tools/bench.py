"""``fts-bench [SUITE ...] [--json] [--json-file FILE] [--quick]``: benchmarks that print figures (never timed tests).

Suites (each a function ``run(quick) -> dict`` of figures; the dicts are merged, in the order
run, into one JSON object: a new suite is one line in ``SUITES``):

- ``core``: one vehicle's law + observer step with K = 0, 10, 50, 200 neighbours
  (``vehicle_step_us``: K -> median microseconds), the law step alone in a compiled loop for
  N = 48, 1000, 10000 (``batch_agent_steps_per_s``) and the fleet step through the Python API,
  neighbour search included, for N = 48 and 1000 (``batch_fleet_step_agent_steps_per_s``).
- ``tick``: the batch simulator's compiled full tick for N = 48, 1000, 10000
  (``batch_tick_agent_steps_per_s``) and each stage's share of it (``tick_stage_share``).
- ``scenario``: paper scenario 5, the loop (``scenario5_wall_s``,
  ``scenario5_agent_steps_per_s``) and the whole ``fts-scenario run paper-5`` command with
  figures (``paper5_command_wall_s``).
- ``sim``: fts-sim with 48 vehicles at 50 Hz (``sim48_cpu_share``).
- ``loop``: the service's sample-to-setpoint latency and CPU share (``loop_latency_us``, ``loop_cpu_share``).
- ``service-start``: a fresh fts-guidance to its first setpoint, warm numba cache and read-only
  install after ``--warm-cache`` (``service_cold_start_s``).

The dispatcher lives here, above every package it times: the core (``guidance.bench``), the
simulators (``sim_bridge``) and the service (``guidance.service.bench``) each hold their own suite
and import nothing above them.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any

Suite = Callable[[bool], dict[str, Any]]

# suite name -> "module:function" (imported lazily so one suite's dependencies don't load others)
SUITES: dict[str, str] = {
    "core": "guidance.bench:run_core",
    "tick": "sim_bridge.bench:run_tick_suite",
    "scenario": "sim_bridge.bench:run_scenario_suite",
    "sim": "sim_bridge.mavsim.bench:run",
    "loop": "guidance.service.bench:run",
    "service-start": "guidance.service.bench:run_start",
}


def _load(name: str) -> Suite:
    target = SUITES[name]
    module, _, func = target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        raise SystemExit(f"fts-bench: suite {name!r} is not available ({exc})") from None
    fn: Suite = getattr(mod, func)
    return fn


def _print_table(results: dict[str, Any]) -> None:
    for key, value in results.items():
        if isinstance(value, dict):
            for sub, v in value.items():
                print(f"{key}[{sub}] = {v}")
        else:
            print(f"{key} = {value}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="fts-bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("suites", nargs="*", help=f"suites to run (default: all): {', '.join(SUITES)}")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument(
        "--json-file", default=None, metavar="FILE", help="also write it to FILE (atomically)"
    )
    ap.add_argument("--quick", action="store_true", help="shorter runs (smoke check, noisier)")
    args = ap.parse_args(argv)
    names = args.suites or list(SUITES)
    for name in names:
        if name not in SUITES:
            ap.error(f"unknown suite {name!r}; known: {', '.join(SUITES)}")
    results: dict[str, Any] = {
        "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0]},
    }
    for name in names:
        part = _load(name)(args.quick)
        clash = sorted(set(part) & set(results))
        if clash:
            raise SystemExit(f"fts-bench: suite {name!r} repeats keys {clash}")
        results.update(part)
    if args.json:
        print(json.dumps(results))
    else:
        _print_table(results)
    if args.json_file:
        tmp = f"{args.json_file}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(results, f, indent=1)
        os.replace(tmp, args.json_file)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
