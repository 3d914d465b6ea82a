"""``fts-scenario``: run a scenario in the batch simulator, check its assumptions, list scenarios.

    fts-scenario run SCENARIO.yaml --out DIR [--seed S] [--set key=value ...] [--strict]
                     [--record-every SECONDS] [--engine compiled|reference]
                     [--no-progress] [--no-figures] [--no-gif] [--figure-workers N]
    fts-scenario check SCENARIO.yaml [--set key=value ...]
    fts-scenario list

Exit codes (``guidance.exitcodes``, README "Exit codes"): 0 done (and the true minimum separation
>= d_m); 2 bad input (config error, named); 6 refused under --strict (an assumption of the paper
is violated); 4 the run finished but the true minimum separation fell below d_m (a safety
failure, written to metrics.json too); 130 interrupted (Ctrl-C: nothing half-written is left
behind).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode

from .scenario import check_assumptions, load_scenario

log = logging.getLogger(__name__)

EXIT_OK = ExitCode.OK
EXIT_CONFIG = ExitCode.BAD_INPUT
EXIT_STRICT = ExitCode.REFUSED
EXIT_UNSAFE = ExitCode.UNSAFE
EXIT_INTERRUPTED = ExitCode.INTERRUPTED

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "config" / "scenarios"


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="fts-scenario", description="Batch simulator for fts-guidance scenarios."
    )
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser(
        "run", help="run a scenario and write metrics.json, trajectories.npz and figures"
    )
    run.add_argument("scenario", type=Path)
    run.add_argument("--out", type=Path, required=True, help="output directory")
    run.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    run.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a scenario key, e.g. --set law.mu=50 --set duration_s=100",
    )
    run.add_argument(
        "--strict",
        action="store_true",
        help="refuse a scenario that violates the paper's assumptions",
    )
    run.add_argument(
        "--record-every",
        type=float,
        default=None,
        metavar="SECONDS",
        help="record interval of trajectories.npz [s] (default: 1/record_rate_hz of the "
        "scenario, 0.1 s); separations are still checked at every plant step",
    )
    run.add_argument(
        "--engine",
        choices=("compiled", "reference"),
        default="compiled",
        help="compiled tick (default) or the readable Python reference loop (same results)",
    )
    run.add_argument(
        "--threads",
        type=int,
        default=1,
        metavar="N",
        help="compiled engine: run the agents in up to N blocks on N threads, one per 256 "
        "agents at most (default 1; worth it from ~1000 agents on an otherwise idle machine, "
        "docs/batch.md); same results at any N",
    )
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures")
    run.add_argument("--no-gif", action="store_true", help="do not draw the animated GIF")
    run.add_argument(
        "--figure-workers",
        type=int,
        default=None,
        metavar="N",
        help="draw the figures in N processes (default: the CPU count, at most 6; 1: in this one)",
    )
    chk = sub.add_parser(
        "check", help="load a scenario and report the paper's assumptions it violates"
    )
    chk.add_argument("scenario", type=Path)
    chk.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("list", help="list the bundled scenarios")
    return ap


def _figures(out: Path, pngs: bool, gif: bool, workers: int) -> None:
    try:
        from .figures import write_figures
    except ImportError as exc:  # figures are optional for a run's success
        log.warning("figures not drawn: %s", exc)
        return
    for p in write_figures(out, out, gif=gif, pngs=pngs, workers=workers):
        print(f"figure: {p}")


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = _parser().parse_args(argv)
    if args.cmd == "list":
        for p in sorted(SCENARIO_DIR.glob("*.yaml")):
            print(p)
        return EXIT_OK
    try:
        sc, warnings = load_scenario(args.scenario, args.overrides)
    except ConfigError as exc:
        print(f"fts-scenario: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    for w in warnings:
        log.warning("%s", w)
    violations = check_assumptions(sc)
    for v in violations:
        log.warning("scenario %s violates %s", sc.name, v)
    if args.cmd == "check":
        print(
            f"{sc.name}: {len(sc.agents)} class-A, {sc.obstacle_set().count} class-B, {len(violations)} assumption violation(s)"
        )
        for v in violations:
            print(f"  {v}")
        return EXIT_OK
    if args.strict and violations:
        print(
            f"fts-scenario: refused under --strict: {len(violations)} assumption violation(s): "
            + "; ".join(map(str, violations)),
            file=sys.stderr,
        )
        return EXIT_STRICT

    from .batch import result_metrics, run_scenario, save_run

    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=round(sc.duration_s), unit="sim s", desc=sc.name, file=sys.stderr)

    def progress(t_s: float) -> None:
        if bar is not None:
            bar.update(round(t_s) - bar.n)

    if args.record_every is not None and not (
        args.record_every > 0.0 and args.record_every < float("inf")
    ):
        print(
            f"fts-scenario: --record-every = {args.record_every}: must be a number of seconds > 0",
            file=sys.stderr,
        )
        return EXIT_CONFIG
    if args.figure_workers is not None and args.figure_workers < 1:
        print(
            f"fts-scenario: --figure-workers = {args.figure_workers}: must be >= 1", file=sys.stderr
        )
        return EXIT_CONFIG
    if args.threads < 1:
        print(f"fts-scenario: --threads = {args.threads}: must be >= 1", file=sys.stderr)
        return EXIT_CONFIG
    try:
        res = run_scenario(
            sc,
            seed=args.seed,
            progress=progress,
            engine=args.engine,
            record_every_s=args.record_every,
            check=False,  # checked above
            threads=args.threads,
        )
        res.violations = violations
    except KeyboardInterrupt:
        print("fts-scenario: interrupted; nothing written", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        if bar is not None:
            bar.close()
    save_run(res, args.out)
    m = result_metrics(res)
    print(f"metrics: {args.out / 'metrics.json'}")
    print(
        f"{sc.name}: min separation {m['min_separation_m']} m (d_m = {sc.law.d_m}), "
        f"{sum(m['reached'])}/{len(m['reached'])} reached within {sc.tolerance_m} m, "
        f"max final error {max(m['final_goal_error_m']):.4f} m, sim {m['sim_time_s']} s in {m['wall_time_s']} s"
    )
    if not (args.no_figures and args.no_gif):
        workers = args.figure_workers or min(os.cpu_count() or 1, 6)
        _figures(args.out, pngs=not args.no_figures, gif=not args.no_gif, workers=workers)
    return EXIT_OK if m["min_separation_ok"] else EXIT_UNSAFE


if __name__ == "__main__":
    raise SystemExit(main())
