"""Command line: ``python -m vtjax.data {validate,synth,preview} ...``.

validate ROOT      per-trial report; exit 0 when the dataset is sound, 1 otherwise
synth --out DIR    write the synthetic dataset (a progress bar on stderr)
preview ROOT TRIAL a contact sheet PNG of a trial's vision and tactile frames
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from vtjax import cli

from .format import DataError, load_dataset, validate
from .synth import DEFAULT_TRIALS, OBJECT_MIXES, synthesize
from .synth.physics import FRAMINGS


def cmd_validate(args: argparse.Namespace) -> int:
    report = validate(args.root, min_frames=args.seq_len)
    print(f"validating {report.root}")
    for problem in report.dataset_problems:
        print(f"  DEFECT  {problem}")
    bad = 0
    for name, problems in report.trial_problems.items():
        if problems:
            bad += 1
            print(f"  {name:<16} DEFECT")
            for problem in problems:
                print(f"      {problem.where}: {problem.what}. Fix: {problem.fix}.")
        else:
            print(f"  {name:<16} ok      {report.trial_info[name]}")
    total = len(report.trial_problems)
    verdict = "sound" if report.ok else "DEFECTIVE"
    print(f"{total - bad} of {total} trials sound, {bad} defective: dataset {verdict}")
    return 0 if report.ok else 1


def cmd_synth(args: argparse.Namespace) -> int:
    out = synthesize(
        args.out,
        trials=args.trials,
        objects=args.objects,
        size=args.size,
        seed=args.seed,
        frames=args.frames,
        fps=args.fps,
        split=tuple(args.split),
        workers=args.workers,
        progress=not args.quiet,
        framing=args.framing,
    )
    print(f"wrote {out}")
    return 0


def cmd_preview(args: argparse.Namespace) -> int:
    ds = load_dataset(args.root, image_size=args.size, min_frames=1)
    if args.trial not in ds.trials:
        raise DataError(f"{args.trial}: no such trial in {args.root}. Fix: pick one of {ds.names}.")
    trial = ds.trials[args.trial]
    picks = np.linspace(0, trial.n_frames - 1, args.columns).round().astype(int)
    sheet = np.concatenate(
        [np.concatenate([m[k] for k in picks], axis=1) for m in (trial.vision, trial.tactile)]
    )
    out = args.out or f"{args.trial}_preview.png"
    cv2.imwrite(out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    print(f"wrote {out} (frames {picks.tolist()}; top vision, bottom tactile)")
    return 0


def positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not a positive integer")
    return value


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m vtjax.data", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    v = sub.add_parser("validate", help="check a dataset folder and report every defect")
    v.add_argument("root", type=Path)
    v.add_argument("--seq-len", type=positive, default=15, help="frames a trial needs (default 15)")
    v.set_defaults(func=cmd_validate)
    s = sub.add_parser("synth", help="generate the synthetic DIGIT + webcam dataset")
    s.add_argument("--out", type=Path, required=True)
    s.add_argument(
        "--trials",
        type=positive,
        default=None,
        help=f"default per --objects: {', '.join(f'{k} {v}' for k, v in DEFAULT_TRIALS.items())}",
    )
    s.add_argument("--objects", choices=sorted(OBJECT_MIXES), default="screw")
    s.add_argument("--size", type=positive, default=64, help="square frame size in pixels")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--frames", type=positive, default=40)
    s.add_argument("--fps", type=float, default=20.0)
    s.add_argument("--split", type=float, nargs=3, default=(40, 15, 5), metavar=("TR", "VA", "TE"))
    s.add_argument(
        "--framing",
        choices=FRAMINGS,
        default="interaction",
        help="camera framed on each trial's push (default), or the fixed wide view of version 2",
    )
    s.add_argument("--workers", type=positive, default=1, help="processes (default 1)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_synth)
    w = sub.add_parser("preview", help="write a contact sheet of one trial")
    w.add_argument("root", type=Path)
    w.add_argument("trial")
    w.add_argument("--out", default=None)
    w.add_argument("--size", type=positive, default=128)
    w.add_argument("--columns", type=positive, default=6)
    w.set_defaults(func=cmd_preview)
    return p


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
