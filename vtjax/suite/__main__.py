"""The paper's experiments as data: train and evaluate every (config, seed), then report.

python -m vtjax.suite run paper --out results/cpu [--seeds 0,1,2] [--only table3,table4]
                                [--scale cpu|paper] [--set section.key=value ...] [--no-wait]
                                [--no-ceilings]
python -m vtjax.suite report results/cpu
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from vtjax import (
    cli,
)
from vtjax.suite.report import write_report
from vtjax.suite.runner import run_suite
from vtjax.suite.spec import SuiteError, list_suites

# --------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m vtjax.suite", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train, evaluate and report every run of a suite")
    run.add_argument("suite", help=f"a suite file or a name in configs/suites/ ({list_suites()})")
    run.add_argument("--out", required=True, help="output folder (run dirs and the report)")
    run.add_argument(
        "--seeds", default="", help="comma-separated training seeds (default: the suite's)"
    )
    run.add_argument("--only", default="", help="comma-separated groups, e.g. table3,table4")
    run.add_argument("--scale", default="cpu", help="cpu (default) or paper")
    run.add_argument(
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a field of every config, e.g. --set train.steps=100",
    )
    run.add_argument(
        "--no-wait",
        action="store_true",
        help="once other processes on --out hold all the unfinished runs, report and exit "
        "instead of waiting for them (docs/experiments.md: several processes on one folder)",
    )
    run.add_argument(
        "--no-ceilings",
        action="store_true",
        help="do not compute the groups' information ceilings (the report says so)",
    )
    report = sub.add_parser("report", help="rebuild OUT/report/ from the finished runs")
    report.add_argument("out", help="the folder of a suite run")
    return parser.parse_args(argv)


def _list(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.command == "report":
            write_report(pathlib.Path(args.out))
            return 0
        try:
            seeds = [int(s) for s in _list(args.seeds)]
        except ValueError:
            raise SuiteError(f"--seeds {args.seeds!r}: give integers, e.g. --seeds 0,1,2") from None
        run_suite(
            args.suite,
            args.out,
            scale=args.scale,
            seeds=seeds,
            only=_list(args.only),
            overrides=args.set,
            wait=not args.no_wait,
            with_ceilings=not args.no_ceilings,
        )
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
