"""Paired final-distance comparisons of the 800- and 3200-step P1 models' planners, on the same
10 episodes (results/control/README.md), with the benchmark's own `comparisons`: each folder's
learned planner is renamed by its training length, so that runs of one config can be paired.

    python results/control/ball-h20-long/pair.py > results/control/ball-h20-long/paired.json
"""

import json
import pathlib

from vtjax.control import benchmark

HERE = pathlib.Path(__file__).parent
VISION = "cem_control_touch_vision_action"
TOUCH = "cem_control_touch_vision_tactile_action"
SOURCES = {  # name here: (folder, planner name there)
    "cem_vision_action_800": (HERE.parent / "ball-h20", VISION),
    "cem_vision_action_3200": (HERE, VISION),
    "cem_vision_tactile_action_800": (HERE.parent / "ball-h20-touch10", TOUCH),
    "cem_vision_tactile_action_3200": (HERE.parent / "ball-h20-long-touch", TOUCH),
    "random": (HERE.parent / "ball-h20", "random"),
    "scripted": (HERE.parent / "ball-h20", "scripted"),
    "cem_true_world": (HERE.parent / "ball-h20", "cem_true_world"),
}


def main() -> None:
    results = {
        name: json.loads((folder / "episodes.json").read_text())[planner]
        for name, (folder, planner) in SOURCES.items()
    }
    print(json.dumps(benchmark.comparisons(results), indent=1))


if __name__ == "__main__":
    main()
