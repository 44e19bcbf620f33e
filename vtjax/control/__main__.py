"""python -m vtjax.control eval: the push benchmark (docs/control.md).

    python -m vtjax.control eval --workdir RUN [--workdir RUN2 ...] --episodes N --out DIR
        [--planners random,scripted,cem_true_world,cem] [--steps 20] [--seed 0]
        [--horizon 10] [--candidates 200] [--iterations 3] [--elites 20]
        [--final-weight 1] [--stop-weight 0] [--magnitude 0.01] [--smoothness 0.05]
        [--cost pixel|image] [--tracker model|true] [--tolerance-mm 10]
        [--goal-mm D | --goal-range-mm LO,HI] [--gifs 2]
        [--objects roll_out --size 32]   (the world, without a --workdir)

Bad input (a missing run, a model without an action input, a goal outside the workspace, an
--out inside a run) prints one `error:` line and exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys

from vtjax import cli
from vtjax.control import benchmark, cem, foresight
from vtjax.control import planners as planners_lib
from vtjax.data import synth
from vtjax.errors import VtjaxError
from vtjax.run import rundir

BASELINES = ("random", "scripted", "cem_true_world")


class UsageError(VtjaxError, ValueError):
    """A command line the benchmark cannot run; the message names the flag."""


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m vtjax.control", description="push benchmark")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("eval", help="run the push benchmark")
    p.add_argument("--workdir", action="append", default=[], help="a trained run (repeatable)")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--out", required=True, help="output folder (not inside a run)")
    p.add_argument(
        "--planners",
        default=",".join((*BASELINES, "cem")),
        help="comma-separated: random, scripted, cem_true_world, cem (every --workdir)",
    )
    p.add_argument("--steps", type=int, default=20, help="frames per episode (at most 39)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--candidates", type=int, default=200)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--elites", type=int, default=20)
    p.add_argument(
        "--final-weight",
        type=float,
        default=cem.Settings.final_weight,
        help="weight of the last step's goal distance in the pixel cost, per unit of each other "
        "step's (1: the horizon average)",
    )
    p.add_argument(
        "--stop-weight",
        type=float,
        default=cem.Settings.stop_weight,
        help="pixel-cost weight per pixel of the designated point's motion over the last "
        "predicted step (0: none)",
    )
    p.add_argument(
        "--magnitude",
        type=float,
        default=cem.Settings.magnitude,
        help="prior weight of the mean squared step (in units of the largest step)",
    )
    p.add_argument(
        "--smoothness",
        type=float,
        default=cem.Settings.smoothness,
        help="prior weight of the mean squared change between steps",
    )
    p.add_argument("--cost", choices=foresight.COSTS, default="pixel")
    p.add_argument("--tracker", choices=planners_lib.TRACKERS, default="model")
    p.add_argument("--tolerance-mm", type=float, default=10.0)
    p.add_argument("--goal-mm", type=float, help="every goal this far along the push (mm)")
    p.add_argument("--goal-range-mm", default="15,50", help="goals drawn from LO,HI mm")
    p.add_argument("--gifs", type=int, default=2, help="episodes shown as GIFs per planner")
    p.add_argument(
        "--objects",
        choices=sorted(synth.OBJECT_MIXES),
        default="roll_out",
        help="object mix of the world when no --workdir is given",
    )
    p.add_argument("--size", type=int, default=32, help="image size without a --workdir")
    p.add_argument("--no-progress", action="store_true")
    return parser.parse_args(argv)


def world_settings(models: dict, args) -> tuple[str, int, str]:
    """(objects, size, framing) of the world: the runs' data settings, which must agree."""
    if not models:
        return args.objects, args.size, "interaction"
    found = {}
    for name, model in models.items():
        d = model.config.data
        if d.root:
            raise foresight.ModelError(
                f"{model.workdir}/config.json: data.root is {d.root!r}; the world is the "
                "built-in generator, so plan with a run trained on synthetic data (data.root "
                "empty)"
            )
        found[name] = (d.synthetic_objects, d.image_size, d.synthetic_framing)
    if len(set(found.values())) > 1:
        raise foresight.ModelError(
            "the runs were trained on different worlds (objects, size, framing): "
            + "; ".join(f"{n}: {v}" for n, v in found.items())
            + ". Benchmark them separately"
        )
    return next(iter(found.values()))


def check_out(out: pathlib.Path, workdirs: list[str]) -> None:
    resolved = out.resolve()
    for workdir in workdirs:
        run = pathlib.Path(workdir).resolve()
        if resolved == run or run in resolved.parents:
            raise rundir.RunDirError(
                f"--out {out} lies inside the run {workdir}; runs are read only here: choose an "
                "--out elsewhere"
            )


def build(args) -> tuple[dict, benchmark.Task, dict]:
    names = [n.strip() for n in args.planners.split(",") if n.strip()]
    unknown = [n for n in names if n not in (*BASELINES, "cem")]
    if unknown:
        raise UsageError(f"--planners: unknown {unknown}; choose from {[*BASELINES, 'cem']}")
    if "cem" in names and not args.workdir:
        raise UsageError("--planners cem needs at least one --workdir (a trained run)")
    if args.episodes < 1 or not 1 <= args.steps <= 39:
        raise UsageError("need --episodes >= 1 and 1 <= --steps <= 39")
    out = pathlib.Path(args.out)
    check_out(out, args.workdir)
    models = {}
    for workdir in args.workdir:
        model = foresight.open_model(workdir)
        name = f"cem_{model.config.name}"
        if name in models:
            name = f"cem_{pathlib.Path(workdir).name}"
        models[name] = model
    objects, size, framing = world_settings(models, args)
    lo, hi = (float(v) for v in args.goal_range_mm.split(","))
    task = benchmark.Task(
        objects, size, framing, args.steps, (lo, hi), args.goal_mm, args.tolerance_mm, args.seed
    )
    try:
        settings = cem.Settings(
            args.horizon,
            args.candidates,
            args.iterations,
            args.elites,
            magnitude=args.magnitude,
            smoothness=args.smoothness,
            final_weight=args.final_weight,
            stop_weight=args.stop_weight,
        )
    except ValueError as err:  # names the field; the flag is its name with dashes
        raise UsageError(f"planner settings: {err}") from None
    planners = {}
    if "random" in names:
        planners["random"] = planners_lib.Random(args.seed)
    if "scripted" in names:
        planners["scripted"] = planners_lib.Scripted()
    if "cem_true_world" in names:
        planners["cem_true_world"] = planners_lib.TrueWorldCEM(settings, args.seed)
    if "cem" in names:
        for name, model in models.items():
            planners[name] = planners_lib.ModelCEM(
                model, settings, args.cost, args.tracker, args.seed
            )
    # Goals are checked before anything is planned: a bad --goal-mm fails at once.
    world = task.world()
    for index in range(args.episodes):
        world.reset(task.seed, index)
        benchmark.make_goal(world, task, index)
    run = {
        "argv": sys.argv[1:],
        "workdirs": {name: str(model.workdir) for name, model in models.items()},
        "settings": dataclasses.asdict(settings),
        "cost": args.cost,
        "tracker": args.tracker,
    }
    return planners, task, run


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    planners, task, run = build(args)
    out = rundir.writable(args.out, "--out")
    results, shown = benchmark.benchmark(
        planners, task, args.episodes, args.gifs, progress=not args.no_progress
    )
    with rundir.replacing(out) as staging:
        summary = benchmark.write_outputs(staging, results, shown, task, run)
    print(benchmark.format_table(summary, task), end="")
    print(f"wrote {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
