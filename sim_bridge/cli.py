"""``fts-scenario``: run a scenario in the batch simulator, check its assumptions, list scenarios.

    fts-scenario run SCENARIO.yaml --out DIR [--seed S] [--set key=value ...] [--strict]
                     [--no-progress] [--no-figures] [--no-gif]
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
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--no-figures", action="store_true", help="do not draw figures")
    run.add_argument("--no-gif", action="store_true", help="draw PNG figures but no animated GIF")
    chk = sub.add_parser(
        "check", help="load a scenario and report the paper's assumptions it violates"
    )
    chk.add_argument("scenario", type=Path)
    chk.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("list", help="list the bundled scenarios")
    return ap


def _figures(out: Path, gif: bool) -> None:
    try:
        from .figures import write_figures
    except ImportError as exc:  # figures are optional for a run's success
        log.warning("figures not drawn: %s", exc)
        return
    for p in write_figures(out, out, gif=gif):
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

    try:
        res = run_scenario(sc, seed=args.seed, progress=progress)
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
    if not args.no_figures:
        _figures(args.out, gif=not args.no_gif)
    return EXIT_OK if m["min_separation_ok"] else EXIT_UNSAFE


if __name__ == "__main__":
    raise SystemExit(main())
