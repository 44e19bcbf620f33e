"""Evaluate a trained run, or predict a recorded trial without its future frames.

    python evaluate.py --workdir runs/quickstart [--split test] [--occlude] [--data PATH]
                       [--checkpoint latest] [--no-attribution] [--explain]
    python evaluate.py predict --workdir runs/quickstart --trial TRIAL_DIR --out OUT

Besides the scores (`vtjax.eval.evaluation`), every evaluation writes attribution.json and prints
what each input contributes (`vtjax.eval.attribution`); `--explain` adds pictures of the CDNA masks
and kernels of the shown samples (`vtjax.eval.explain`).

Exit status: 0 done, 2 missing checkpoint, bad config, bad data or an unwritable output folder,
130 interrupted.
"""

from __future__ import annotations

import argparse
import sys

from vtjax import cli
from vtjax.eval import attribution, evaluation, explain, forecast
from vtjax.run import distributed


def parse_evaluate(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Score a checkpoint of a run (the best one).")
    parser.add_argument("--workdir", required=True, help="run directory written by train.py")
    parser.add_argument("--split", choices=("train", "val", "test"), help="default: eval.split")
    parser.add_argument(
        "--occlude",
        action="store_true",
        help="occlude the contact box of every vision input frame and report errors inside and "
        "outside the box (writes WORKDIR/eval-occluded/ for a run trained without occlusion)",
    )
    parser.add_argument(
        "--out", help="output folder (default WORKDIR/eval/, WORKDIR/eval-SPLIT/ for other splits)"
    )
    parser.add_argument(
        "--data",
        metavar="PATH",
        help="the run's dataset (the folder with dataset.json), when it moved since training",
    )
    parser.add_argument(
        "--checkpoint",
        choices=("best", "latest"),
        help="best (the default: lowest validation MAE; the latest one when no best is intact) "
        "or latest (the last step trained; writes WORKDIR/eval-latest/)",
    )
    parser.add_argument(
        "--no-attribution",
        action="store_true",
        help="skip the attribution (the model scored again with its condition and actions "
        "ablated, per trial; writes attribution.json)",
    )
    parser.add_argument(
        "--explain",
        action="store_true",
        help="also write explain/sample<i>_<trial>_<start>.png: ground truth, prediction, CDNA "
        "masks and kernels over time for the eval.num_samples shown windows",
    )
    distributed.add_arguments(parser)
    return parser.parse_args(argv)


def parse_predict(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="evaluate.py predict",
        description="Predict a recorded trial from its first frame, its condition frames and "
        "its actions; writes OUT/pred_XXX.png and OUT/prediction.gif.",
    )
    parser.add_argument("--workdir", required=True, help="run directory written by train.py")
    parser.add_argument("--trial", required=True, help="a trial folder in the dataset format")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--steps", type=int, help="frames to predict (default: to the end)")
    return parser.parse_args(argv)


@cli.command
def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        if argv[:1] == ["predict"]:
            args = parse_predict(argv[1:])
            predictions = forecast.predict(args.workdir, args.trial, args.out, steps=args.steps)
            print(f"wrote {len(predictions)} predicted frames to {args.out}/")
        else:
            args = parse_evaluate(argv)
            distributed.initialize_from(args)  # before anything touches a JAX device
            evaluators: list = [evaluation.Scores]
            if distributed.is_single_process():
                evaluators += [] if args.no_attribution else [attribution.Attribution]
                evaluators += [explain.Explain] if args.explain else []
            elif distributed.is_main_process() and not args.no_attribution:
                print(attribution.SINGLE_PROCESS_ONLY.format(workdir=args.workdir), file=sys.stderr)
            report = evaluation.evaluate(
                args.workdir,
                evaluators,
                split=args.split,
                occlude=args.occlude or None,
                out=args.out,
                data_root=args.data,
                mesh=distributed.make_mesh(0),
                checkpoint=args.checkpoint,
            )
            if "attribution" in report:
                print(attribution.format_table(report["attribution"]))
            if "explain" in report:
                pictures = report["explain"]["pictures"]
                print(f"wrote {len(pictures)} explanation pictures to {pictures[0].parent}/")
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    finally:
        distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
