"""How linearly does the condition encoder's pooled latent encode log a_roll? The latent's
spatial mean and max (the `model.condition_pool` vector, `[2 * 64w]`) after each roll_out
window's first two tactile frames (in contact), for a trained run's encoder and for the same
architecture at a random initialisation (key train.seed): a leave-one-trial-out ridge
regression of log a_roll, and the features' spread over windows relative to their magnitude.

    python pooled_probe.py RUN DATASET   (RUN trained with model.condition="tactile")
"""

import sys

import jax
import jax.numpy as jnp
import numpy as np

from vtjax import data
from vtjax.model import predictor
from vtjax.run import restore

params, config, meta, _ = restore.restore_best(sys.argv[1])
model = config.model
dataset = data.load_dataset(sys.argv[2], config.data.image_size, False, min_frames=15)
initial = predictor.init_params(config, jax.random.PRNGKey(config.train.seed))


def pooled(p, frames):
    """The pooled latent `[2C]` after the tactile frames `[T, H, W, 3]` in order."""
    state = None
    for frame in frames:
        latent, state, _ = predictor._run_stages(
            p["condition_encoder"],
            predictor.CONDITION_ENCODER,
            frame[None],
            state,
            model.layer_norm_epsilon,
            jnp.float32,
            model.conv_algorithm,
        )
    return np.concatenate([latent.mean((1, 2))[0], latent.max((1, 2))[0]])


def ridge_r2(x, y, group, lam):
    """Leave-one-trial-out R^2 of a ridge regression on standardised features."""
    prediction = np.zeros_like(y)
    for held in np.unique(group):
        fit, test = group != held, group == held
        mean, std = x[fit].mean(0), x[fit].std(0) + 1e-8
        a = (x[fit] - mean) / std
        w = np.linalg.solve(a.T @ a + lam * np.eye(a.shape[1]), a.T @ (y[fit] - y[fit].mean()))
        prediction[test] = ((x[test] - mean) / std) @ w + y[fit].mean()
    return 1 - ((prediction - y) ** 2).sum() / ((y - y.mean()) ** 2).sum()


for label, p in (("trained", params), ("initial", initial)):
    features, target, group = [], [], []
    for i, name in enumerate(dataset.names):
        trial = dataset.trials[name]
        a_roll = float(trial.meta["params"]["object"]["a_roll"])
        for start in data.select_starts(trial, 15, 1, "before_separation", 0):
            frames = jnp.asarray(trial.tactile[start : start + 2].astype(np.float32) / 255)
            features.append(pooled(p, frames))
            target.append(np.log(a_roll))
            group.append(i)
    x, y, g = map(np.asarray, (features, target, group))
    spread = x.std(0).mean() / (np.abs(x).mean() + 1e-12)
    fits = " ".join(f"ridge {lam}: R^2 {ridge_r2(x, y, g, lam):.3f}" for lam in (1, 10, 100))
    print(f"{label}: {len(y)} windows, {x.shape[1]} features, spread {spread:.4f}; {fits}")
