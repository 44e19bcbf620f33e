"""Diagnostic, not a vtjax option: the statistics that standardise a frozen condition encoder's
pooled latent the way the action columns are standardised, over the training set.

Runs the condition encoder at the run's initial parameters (what `train.freeze_condition_encoder`
keeps: `vtjax.run.state.init_state`'s key) over every step of the training windows and writes
the mean and std of each pooled feature (`[2 * 64w]`, the `model.condition_pool` vector).
`standardised_pool.patch`, applied to a scratch copy of the repository, makes the predictor
read them from $POOL_STATS and feed (vector - mean) / std at the bottleneck.

    python pool_stats.py OUT.npz --config C --set ... model.condition_pool=true \
        train.freeze_condition_encoder=true
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import config as config_lib
from vtjax import model
from vtjax.model import predictor
from vtjax.run import rundata

out, args = sys.argv[1], sys.argv[2:]
config = config_lib.load(args[args.index("--config") + 1], args[args.index("--set") + 1 :])
init_key, _ = jax.random.split(jax.random.PRNGKey(config.train.seed))
params = model.init_params(config, init_key)
run_data = rundata.setup_data(config)
settings = config.model


@jax.jit
def pooled_steps(frames):
    """The pooled latent after each frame: `[B, T, H, W, 3]` -> `[B, T, 2C]`."""

    def body(state, frame):
        latent, state, _ = predictor._run_stages(
            params["condition_encoder"],
            predictor.CONDITION_ENCODER,
            frame,
            state,
            settings.layer_norm_epsilon,
            jnp.float32,
            settings.conv_algorithm,
        )
        return state, jnp.concatenate([latent.mean((1, 2)), latent.max((1, 2))], -1)

    state = predictor._zero_stage_states(
        predictor.CONDITION_ENCODER, frames.shape[0], config.data.image_size, 3, settings.width
    )
    _, vectors = jax.lax.scan(body, state, jnp.swapaxes(frames, 0, 1))
    return jnp.swapaxes(vectors, 0, 1)


rows = []
for batch in rundata.split_iterator(config, run_data, "train", batch_size=16):
    vectors = np.asarray(pooled_steps(jnp.asarray(batch["tactile"])))
    rows.append(vectors.reshape(-1, vectors.shape[-1]))
x = np.concatenate(rows)
np.savez(out, mean=x.mean(0), std=x.std(0) + 1e-6)
print(f"{x.shape[0]} vectors of {x.shape[1]} features written to {out}")
