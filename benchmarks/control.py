"""Time of one CEM planning step with a learned model on this machine (docs/control.md).

    python benchmarks/control.py [--workdir RUN] [--size 32] [--width 0.25]
                                 [--candidates 200] [--horizon 10] [--iterations 3] [--repeats 3]

A planning step is `--iterations` jitted scorings of `--candidates` plans of `--horizon` steps
(`vtjax.control.foresight.jit_score`, designated-pixel cost) plus CEM's refits. With
`--workdir` the run's model plans in its own world; without, an untrained quickstart model of
`--width` at `--size` px (timing only: the numbers do not depend on the weights). Prints the
compile time (first step) and the median of `--repeats` further steps, as JSON.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import tempfile
import time

from vtjax import config as config_lib
from vtjax.control import cem, foresight
from vtjax.control import planners as planners_lib
from vtjax.control import world as world_lib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def untrained(folder: pathlib.Path, size: int, width: float) -> pathlib.Path:
    """A run folder with a fresh quickstart checkpoint (vision + touch + action) at `size` px."""
    config = config_lib.load(
        ROOT / "configs" / "quickstart.json",
        [f"data.image_size={size}", f"model.width={width}"],
    )
    return foresight.write_untrained_run(folder, config)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir")
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--width", type=float, default=0.25)
    parser.add_argument("--candidates", type=int, default=200)
    parser.add_argument("--horizon", type=int, default=10)
    parser.add_argument("--iterations", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = args.workdir or untrained(pathlib.Path(tmp) / "run", args.size, args.width)
        model = foresight.open_model(workdir)
        d = model.config.data
        world = world_lib.PushWorld(
            d.synthetic_objects, d.image_size, 40, framing=d.synthetic_framing
        )
        first = world.reset(0, 0)
        point = world.goal_point(20.0)
        goal = planners_lib.Goal(point, world.pixel(point), world.goal_image(point), 20.0)
        settings = cem.Settings(
            args.horizon, args.candidates, args.iterations, max(1, args.candidates // 10)
        )
        planner = planners_lib.ModelCEM(model, settings)
        planner.begin(world, goal, 0, first)
        times = []
        for _ in range(1 + args.repeats):
            start = time.perf_counter()
            planner.act(world, first)
            times.append(time.perf_counter() - start)
    report = {
        "workdir": args.workdir,
        "size": d.image_size,
        "width": model.config.model.width,
        "condition": model.condition,
        "candidates": args.candidates,
        "horizon": args.horizon,
        "iterations": args.iterations,
        "context_frames": model.context_frames,
        "first_step_s (compile + step)": times[0],
        "step_s (median)": statistics.median(times[1:]),
        "steps_s": times[1:],
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
