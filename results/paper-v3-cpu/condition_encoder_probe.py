"""How much of the difference between two windows' condition inputs survives the condition
encoder of a trained run, and how much at initialisation (condition-encoder.md here).

For 8 test windows of each run, at context frame 3: the condition frames of window i and of
window 7 - i (another trial's) are run through the condition encoder stage by stage from the
zero state; the printed figure per stage is mean |h_i - h_j| / mean |h_i|. Then the loss
gradient's mean magnitude with respect to the target and the condition input frames.

    python results/paper-v3-cpu/condition_encoder_probe.py RUN [RUN ...]
"""

import sys

import jax
import jax.numpy as jnp

from vtjax import data, model
from vtjax.model import predictor
from vtjax.run import restore, rundata


def relative(x, y) -> float:
    return float(jnp.abs(x - y).mean() / jnp.abs(x).mean())


def stage_differences(params, config, x, y) -> list[float]:
    """Relative difference of the two inputs `[B, H, W, 3]` after each condition-encoder stage."""
    m = config.model
    out = [relative(x, y)]
    for stage in predictor.CONDITION_ENCODER:
        run = (params, (stage,))
        x, _, _ = predictor._run_stages(*run, x, None, m.layer_norm_epsilon, jnp.float32, "direct")
        y, _, _ = predictor._run_stages(*run, y, None, m.layer_norm_epsilon, jnp.float32, "direct")
        out.append(relative(x, y))
    return out


def main(workdirs: list[str]) -> None:
    names = ["input"] + [stage[1] for stage in predictor.CONDITION_ENCODER]
    print("| run | params | " + " | ".join(names) + " | dL/d target | dL/d condition |")
    print("| --- | --- | " + " | ".join("---" for _ in names) + " | --- | --- |")
    for workdir in workdirs:
        trained, config, meta, _ = restore.restore_best(workdir)
        stats = data.ActionStats.from_dict(meta["action_stats"])
        run_data = rundata.setup_data(config, meta["data_root"], meta["splits"], stats)
        batch = next(iter(rundata.split_iterator(config, run_data, "test", batch_size=8)))
        batch = {k: jnp.asarray(batch[k]) for k in ("vision", "tactile", "action")}
        target, condition = config.model.target, config.model.condition
        # step 3's condition input: the frame itself (and the option channels it is fed with)
        fed = model.multistep.condition_steps(config, batch[condition])[:, 3]
        initial = model.init_params(config, jax.random.key(0))
        for label, params in (("trained", trained), ("init", initial)):
            encoder = params["condition_encoder"]
            spread = stage_differences(encoder, config, fed, fed[::-1])
            grads = jax.grad(model.loss, argnums=2)(params, config, batch, context_frames=4)
            print(
                f"| {workdir.rstrip('/').split('/')[-1]} | {label} | "
                + " | ".join(f"{v:.4f}" for v in spread)
                + f" | {float(jnp.abs(grads[target]).mean()):.1e}"
                + f" | {float(jnp.abs(grads[condition]).mean()):.1e} |"
            )


if __name__ == "__main__":
    main(sys.argv[1:])
