"""Where does a trained condition encoder lose its input? (README.md here)

For 16 test windows at context step 3, each condition-encoder stage run from the zero state,
with the trained parameters and with the run's own initialisation (`train.seed`'s key): the
relative difference mean |h_x - h_y| / mean |h_x| between the features of the real condition
frames x and (a) another window's, (b) zeros; the share of channels that are 0 at every
position of the batch (dead after ReLU). Then, per kernel of the condition and target
encoders, |trained - init| / |init| (Frobenius norms).

    python encoder_probe.py RUN
"""

import sys

import jax
import jax.numpy as jnp

from vtjax import data, model
from vtjax.model import predictor
from vtjax.run import restore, rundata


def relative(x, y) -> float:
    return float(jnp.abs(x - y).mean() / jnp.abs(x).mean())


def main(workdir: str) -> None:
    trained, config, meta, _ = restore.restore_best(workdir)
    stats = data.ActionStats.from_dict(meta["action_stats"])
    run_data = rundata.setup_data(config, meta["data_root"], meta["splits"], stats)
    batch = next(iter(rundata.split_iterator(config, run_data, "test", batch_size=16)))
    fed = model.multistep.condition_steps(config, jnp.asarray(batch[config.model.condition]))
    fed = fed[:, 3]
    initial = model.init_params(config, jax.random.split(jax.random.PRNGKey(config.train.seed))[0])
    epsilon = config.model.layer_norm_epsilon
    print("| params | stage | other window | zeros | dead |")
    print("| --- | --- | --- | --- | --- |")
    for label, params in (("trained", trained), ("init", initial)):
        x, y, z = fed, fed[::-1], jnp.zeros_like(fed)
        for stage in predictor.CONDITION_ENCODER:
            run = (params["condition_encoder"], (stage,))
            x, y, z = (
                predictor._run_stages(*run, v, None, epsilon, jnp.float32, "direct")[0]
                for v in (x, y, z)
            )
            dead = float((jnp.abs(x).max(axis=(0, 1, 2)) == 0).mean())
            differences = f"{relative(x, y):.4f} | {relative(x, z):.2f}"
            print(f"| {label} | {stage[1]} | {differences} | {dead:.2f} |")
    print("\n| encoder | kernel | moved / init norm |\n| --- | --- | --- |")
    for branch in ("condition_encoder", "target_encoder"):
        init = dict(jax.tree_util.tree_leaves_with_path(initial[branch]))
        for path, value in jax.tree_util.tree_leaves_with_path(trained[branch]):
            if value.ndim >= 2:
                moved = jnp.linalg.norm(value - init[path]) / jnp.linalg.norm(init[path])
                print(f"| {branch} | {jax.tree_util.keystr(path)} | {float(moved):.2f} |")


if __name__ == "__main__":
    main(sys.argv[1])
