"""How well does the learned model foresee the designated point's motion while it plans?

Plays one episode of the mixed-scene benchmark with CEM through a trained run, the designated
pixel reset to the truth at every frame (`--tracker true`), and prints per frame: the executed
step (mm), the true pixel motion of the object centre over it, the model's predicted motion
(the expected pixel after the executed step under the carried distribution) and the plan's
predicted motion to its horizon's end.

    python results/control/mixed-h20/motion_check.py RUN EPISODE
"""

import sys

import numpy as np

from vtjax.control import benchmark, cem, foresight, planners


def expected_pixel(prob: np.ndarray) -> np.ndarray:
    """The mean (row, col) of a pixel distribution `[S, S]` (or `[S, S, 1]`)."""
    prob = np.asarray(prob).reshape(prob.shape[0], prob.shape[1])
    rows, cols = np.indices(prob.shape)
    return np.array([(prob * rows).sum(), (prob * cols).sum()]) / prob.sum()


def main() -> int:
    run, index = sys.argv[1], int(sys.argv[2])
    task = benchmark.Task(objects="mixed", size=32, steps=20, goal_range_mm=(15.0, 40.0))
    settings = cem.Settings(
        horizon=20,
        candidates=40,
        iterations=2,
        elites=8,
        magnitude=1.0,
        final_weight=20.0,
        stop_weight=5.0,
    )
    planner = planners.ModelCEM(foresight.open_model(run), settings, tracker="true")
    world = task.world()
    observation = world.reset(task.seed, index)
    planner.begin(world, benchmark.make_goal(world, task, index), index, observation)
    print("frame step_mm true_px predicted_px plan_end_px contact")
    for frame in range(task.steps):
        before = world.pixel(world.object_centre())
        displacement, preview = planner.act(world, observation)
        probs = preview["probs"]
        observation, state, _ = world.step(displacement)
        moved = np.hypot(*(world.pixel(world.object_centre()) - before))
        predicted = np.hypot(*(expected_pixel(probs[0]) - before))
        plan_end = np.hypot(*(expected_pixel(probs[-1]) - before))
        step = 1000.0 * np.hypot(*displacement)
        print(f"{frame} {step:.1f} {moved:.2f} {predicted:.2f} {plan_end:.2f} {state.contact}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
