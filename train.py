"""Train one experiment, then score its best checkpoint on the test split; resumes
automatically when the run directory holds a checkpoint.

    python train.py --config configs/quickstart --workdir runs/quickstart
    python train.py --config configs/vision_tactile_action --workdir runs/vta --set train.steps=500

The final evaluation prints the table and writes WORKDIR/eval/ as `evaluate.py --workdir
WORKDIR` does (`--no-eval` skips it). Exit status: 0 done, 1 non-finite loss, 2 bad config, run
directory, data or disk, 128 + the signal when stopped by one after saving a checkpoint: 130
Ctrl-C (SIGINT), 143 SIGTERM (a preemption notice; docs/scaling.md).

Training is data-parallel over every local device (`--set train.devices=N` for fewer). A
multi-host run starts this command once per host with `--coordinator HOST:PORT
--num-processes P --process-id I` (or the VTJAX_* variables, or under SLURM); process 0 alone
writes the run directory's logs and the evaluation. See docs/scaling.md.
"""

from __future__ import annotations

import argparse
import sys

from vtjax import cli, training
from vtjax import config as config_lib
from vtjax.eval import attribution, evaluation
from vtjax.run import distributed


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", required=True, help="configs/NAME (with or without .json)")
    parser.add_argument("--workdir", required=True, help="run directory (created if missing)")
    parser.add_argument(
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override config fields, e.g. --set train.steps=100 train.batch_size=4",
    )
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help="start afresh in a used --workdir: its old contents move to WORKDIR.old-N",
    )
    parser.add_argument(
        "--no-eval",
        action="store_true",
        help="skip the final evaluation of the best checkpoint on the test split",
    )
    parser.add_argument(
        "--no-attribution",
        action="store_true",
        help="in the final evaluation, skip the attribution (the ablated-input rollouts)",
    )
    distributed.add_arguments(parser)
    return parser.parse_args(argv)


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        distributed.initialize_from(args)  # before anything touches a JAX device
        config = config_lib.load(args.config, args.set)
        mesh = distributed.make_mesh(config.train.devices)
        result = training.train(config, args.workdir, overwrite=args.overwrite, mesh=mesh)
        if result.status == "interrupted":
            return 128 + result.signal
        best = "n/a" if result.best_val_mae is None else f"{result.best_val_mae:.4f}"
        if distributed.is_main_process():
            print(f"trained to step {result.step}; best validation MAE {best}")
        if not args.no_eval:
            evaluators: list = [evaluation.Scores]
            attribute = not args.no_attribution
            if attribute and distributed.is_single_process():
                evaluators.append(attribution.Attribution)
            elif attribute and distributed.is_main_process():
                print(attribution.SINGLE_PROCESS_ONLY.format(workdir=args.workdir), file=sys.stderr)
            report = evaluation.evaluate(args.workdir, evaluators, mesh=mesh)
            if "attribution" in report:
                print(attribution.format_table(report["attribution"]))
    finally:
        distributed.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
