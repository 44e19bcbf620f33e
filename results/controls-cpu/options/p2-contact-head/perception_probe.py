"""Can a small network read the contact onset off the vision frames at all? A perception probe
for the approach control (P2), outside the predictor:

    python results/controls-cpu/options/p2-contact-head/perception_probe.py --size 32 [--size 64]

On the control's generated data (`--trials` approach trials, 60 as the suite's CPU scale, split
in proportion 40/5/15 as it splits them), a classifier reads the vision frames t and t + 1 (6
channels) and predicts state.csv's contact at t + 1: three stride-2 3x3 convolutions of 16, 32
and 32 channels with ReLU, spatial mean and max, dense -> 1; Adam (learning rate 1e-3), batches
of 64 frame pairs, `--steps` steps (2000), seed 0. It prints the train split's accuracy (how
well the probe fits) and the test accuracy over every frame pair and at the contact onsets (the
first frame in contact) and the frame before them, beside the step-index prior (the train
split's majority contact at each frame index). Nothing is written.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

from vtjax import data
from vtjax.model import layers

CHANNELS = (16, 32, 32)


def frame_pairs(size: int, trials: int) -> dict:
    """Per split: vision pairs `[N, H, W, 6]`, contact at t + 1 `[N]`, frame index t + 1 `[N]`
    and whether t + 1 is an onset or the frame before one `[N]` each."""
    root = data.ensure_synthetic(
        "data/synthetic", "approach", trials, size, 0, progress=False, framing="interaction"
    )
    dataset = data.load_dataset(root, image_size=size)
    splits = data.split_names(dataset.names, (40, 5, 15), 0)
    out = {}
    for split, names in splits.items():
        pairs, contact, index, onset, before = [], [], [], [], []
        for name in names:
            trial = dataset.trials[name]
            frames = trial.vision.astype(np.float32) / 255
            touching = data.contact_targets(trial)[:, 0] > 0.5
            first = np.flatnonzero(touching)[:1]
            for t in range(1, trial.n_frames):
                pairs.append(np.concatenate([frames[t - 1], frames[t]], axis=-1))
                contact.append(touching[t])
                index.append(t)
                onset.append(bool(first.size) and t == first[0])
                before.append(bool(first.size) and t == first[0] - 1)
        out[split] = {
            "pairs": np.stack(pairs),
            "contact": np.array(contact, np.float32),
            "index": np.array(index),
            "onset": np.array(onset),
            "before": np.array(before),
        }
    return out


def init(key: jax.Array) -> dict:
    keys = jax.random.split(key, len(CHANNELS) + 1)
    params, cin = {}, 6
    for i, (k, c) in enumerate(zip(keys[:-1], CHANNELS, strict=True)):
        params[f"conv{i}"] = layers.init_conv(k, 3, cin, c)
        cin = c
    params["dense"] = layers.init_dense(keys[-1], 2 * cin, 1)
    return params


def logits(params: dict, x: jax.Array) -> jax.Array:
    for i in range(len(CHANNELS)):
        x = jax.nn.relu(layers.conv(params[f"conv{i}"], x, stride=2))
    pooled = jnp.concatenate([jnp.mean(x, axis=(1, 2)), jnp.max(x, axis=(1, 2))], -1)
    return layers.dense(params["dense"], pooled)[:, 0]


def probe(size: int, steps: int, trials: int) -> None:
    splits = frame_pairs(size, trials)
    train, test = splits["train"], splits["test"]
    tx = optax.adam(1e-3)
    params = init(jax.random.key(0))
    opt_state = tx.init(params)

    @jax.jit
    def update(params, opt_state, x, y):
        def loss(p):
            z = logits(p, x)
            return jnp.mean(jnp.logaddexp(0.0, z) - y * z)

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    rng = np.random.default_rng(0)
    for _ in range(steps):
        rows = rng.integers(0, len(train["contact"]), 64)
        params, opt_state, _ = update(
            params, opt_state, train["pairs"][rows], train["contact"][rows]
        )
    predict = jax.jit(logits)

    def classify(pairs):
        return np.concatenate(
            [np.asarray(predict(params, pairs[i : i + 256])) > 0 for i in range(0, len(pairs), 256)]
        )

    guess = classify(test["pairs"])
    fitted = np.mean(classify(train["pairs"]) == (train["contact"] > 0.5))
    print(
        f"{size} px, {trials} trials, train split ({len(train['contact'])} pairs): "
        f"probe accuracy {fitted:.3f}"
    )
    truth = test["contact"] > 0.5
    prior = {
        t: train["contact"][train["index"] == t].mean() > 0.5 for t in np.unique(train["index"])
    }
    by_index = np.array([prior.get(t, False) for t in test["index"]])
    for name, mask in (
        ("all frame pairs", np.ones_like(truth)),
        ("onsets", test["onset"]),
        ("frames before an onset", test["before"]),
    ):
        print(
            f"{size} px, {trials} trials, {name} ({int(mask.sum())}): probe accuracy "
            f"{np.mean(guess[mask] == truth[mask]):.3f}, step-index prior "
            f"{np.mean(by_index[mask] == truth[mask]):.3f}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, action="append", default=None)
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--trials", type=int, default=60)
    args = parser.parse_args()
    for size in args.size or [32]:
        probe(size, args.steps, args.trials)


if __name__ == "__main__":
    main()
