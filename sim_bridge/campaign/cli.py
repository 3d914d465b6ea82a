"""``fts-campaign``: run a safety campaign and report on it (docs/campaigns.md).

    fts-campaign run SPEC.yaml --out DIR [--workers N | --scheduler tcp://HOST:8786]
                     [--count N] [--set key=value ...] [--no-progress]
    fts-campaign report DIR [--worst K] [--no-plots]
    fts-campaign check SPEC.yaml [--set key=value ...] [--preview N]

``run`` is resumable: run the same command again after a kill and it runs only the scenarios not
yet stored. Exit codes (``guidance.exitcodes``): 0 done (failing scenarios are results, counted
in the report, not errors); 2 bad input (the spec, DIR or the scheduler, named); 130 interrupted
(every finished scenario is stored; run again to continue).
"""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from guidance.errors import ConfigError
from guidance.exitcodes import ExitCode

log = logging.getLogger(__name__)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fts-campaign", description="Safety campaigns.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run", help="run (or resume) a campaign into DIR")
    run.add_argument("spec", type=Path)
    run.add_argument("--out", type=Path, required=True, help="results directory")
    eng = run.add_mutually_exclusive_group()
    eng.add_argument(
        "--workers", type=int, default=None, help="local worker processes (default: one per CPU)"
    )
    eng.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:8786",
        help="run on an existing Dask distributed cluster",
    )
    run.add_argument(
        "--count", type=int, default=None, help="number of scenarios (default: the spec's)"
    )
    run.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    rep = sub.add_parser("report", help="write DIR/report/report.md, report.html and plots")
    rep.add_argument("dir", type=Path)
    rep.add_argument("--worst", type=int, default=10, help="how many closest scenarios to list")
    rep.add_argument("--no-plots", action="store_true")
    chk = sub.add_parser("check", help="load a spec, print its families and hash")
    chk.add_argument("spec", type=Path)
    chk.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    chk.add_argument(
        "--preview", type=int, default=0, help="generate the first N scenarios and list them"
    )
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    args = _parser().parse_args(argv)
    from .spec import load_campaign

    try:
        if args.cmd == "report":
            from .report import build_report

            md = build_report(args.dir, worst=args.worst, plots=not args.no_plots)
            print(f"report: {md}")
            print(f"report: {md.with_suffix('.html')}")
            return ExitCode.OK
        c = load_campaign(args.spec, args.overrides)
        if args.cmd == "check":
            print(
                f"{c.spec.name}: spec hash {c.spec_hash}, seed {c.spec.seed}, {c.spec.scenarios} scenarios"
            )
            w = sum(f.weight for f in c.spec.families)
            for f in c.spec.families:
                print(f"  {f.name}: generator {f.generator}, weight {f.weight / w:.2f}, "
                      f"accept {f.accept}, breaks {f.breaks or '-'}")  # fmt: skip
            if args.preview:
                from .generate import generate

                for i in range(args.preview):
                    g = generate(c, i)
                    sc = g.scenario
                    print(f"  [{i}] {g.family} seed={g.seed} N={len(sc.agents)} "
                          f"M={sc.obstacle_set().count} T={sc.duration_s:g} s wind={sc.wind.kind} "
                          f"sensing={sc.sensing.model} attempts={g.attempts} "
                          f"findings={[v.assumption for v in g.violations]}")  # fmt: skip
            return ExitCode.OK
        if args.workers is not None and args.workers < 1:
            raise ConfigError("--workers", args.workers, "must be >= 1")
        if args.count is not None and args.count < 1:
            raise ConfigError("--count", args.count, "must be >= 1")
        from .runner import run_campaign

        try:
            ran, stored = run_campaign(
                c,
                args.out,
                workers=args.workers,
                scheduler=args.scheduler,
                count=args.count,
                progress=not args.no_progress,
            )
        except KeyboardInterrupt:
            print(
                "fts-campaign: interrupted; every finished scenario is stored, run the same "
                "command again to continue",
                file=sys.stderr,
            )
            return ExitCode.INTERRUPTED
        print(f"fts-campaign: ran {ran}, {stored} stored in {args.out / 'results.sqlite'}")
        print(f"next: fts-campaign report {args.out}")
        return ExitCode.OK
    except ConfigError as exc:
        print(f"fts-campaign: {exc}", file=sys.stderr)
        return ExitCode.BAD_INPUT


if __name__ == "__main__":
    raise SystemExit(main())
