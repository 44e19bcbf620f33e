"""Does a learned model foresee a released ball's roll? (results/control/README.md)

For episodes 0-9 of seed 0 of the roll-out world: push along the push direction at 6 mm per
frame until the ball has moved 1.5 pixels (at most 12 frames), then hold the finger still for
20 frames. Compares the designated pixel's motion over those 20 frames in the world with the
model's prediction (the expected position of the distribution carried through its CDNA
kernels and masks, `vtjax.control.costs`), with the future touch held at the last observed
frame (the planner's way) and, for a touch model, with the real future tactile frames.

    python results/control/roll-check/roll_check.py RUN [RUN ...] --out FILE.json
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import model as model_lib
from vtjax.control import costs, foresight
from vtjax.control import world as world_lib

H = 20


def carried(model, predict, context: dict, future_tactile: np.ndarray, start) -> np.ndarray:
    """Expected designated-pixel positions `[H, 2]` over H still steps from `start` `[2]`."""
    c, size = model.context_frames, model.config.data.image_size
    poses = np.concatenate([context["pose"], np.repeat(context["pose"][-1:], H, 0)])
    s = model.stats
    batch = {
        "vision": np.concatenate([context["vision"], np.zeros((H, size, size, 3), np.float32)])[
            None
        ],
        "action": foresight.action_features(jnp.asarray(poses), s.form, s.mean, s.std)[None],
    }
    if model.condition == "tactile":
        batch["tactile"] = np.concatenate([context["tactile"], future_tactile])[None]
    kernels, masks = predict(model.params, batch)
    prob, out = jnp.asarray(costs.pixel_distribution(start, size)), []
    for t in range(c - 1, c - 1 + H):
        prob = costs.propagate_pixel(prob[None], kernels[0, t][None], masks[0, t][None])[0]
        out.append(np.asarray(costs.expected_position(prob)))
    return np.stack(out)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    models = [foresight.open_model(run) for run in args.runs]
    d = models[0].config.data
    world = world_lib.PushWorld(d.synthetic_objects, d.image_size, 40, framing="interaction")
    predicts = []
    for model in models:
        config, c = model.config, model.context_frames

        def aux(params, batch, config=config, c=c):
            _, found = model_lib.rollout(params, config, batch, context_frames=c, return_aux=True)
            return found["kernels"], found["masks"]

        predicts.append(jax.jit(aux))
    rows = []
    for index in range(10):
        first = world.reset(0, index)
        history = [first] * max(m.context_frames for m in models)
        start = world.pixel(world.object_centre())
        pushed = 0
        while pushed < 12 and np.hypot(*(world.pixel(world.object_centre()) - start)) < 1.5:
            observation, _, _ = world.step(world_lib.push_displacement(world, 6.0))
            history = [*history[1:], observation]
            pushed += 1
        now = world.pixel(world.object_centre())
        future = [world.step(np.zeros(2))[0] for _ in range(H)]
        true_px = world.pixel(world.object_centre()) - now
        row = {"episode": index, "pushed_frames": pushed, "true_roll_px": float(np.hypot(*true_px))}
        real_tactile = np.stack([o.tactile for o in future]).astype(np.float32) / 255.0
        for model, predict in zip(models, predicts, strict=True):
            context = foresight.as_context(history[-model.context_frames :])
            held = np.repeat(context["tactile"][-1:], H, 0)
            name = model.config.name
            path = carried(model, predict, context, held, now)
            row[f"{name} (touch held)"] = float(np.hypot(*(path[-1] - now)))
            if model.condition == "tactile":
                path = carried(model, predict, context, real_tactile, now)
                row[f"{name} (real future touch)"] = float(np.hypot(*(path[-1] - now)))
        rows.append(row)
        print(json.dumps(row))
    with open(args.out, "w") as f:
        json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
