"""How well each P2 run's contact head reads the contact state of the predicted frame, on the
test windows, with the run's own rollout (one ground-truth context frame, as evaluation):

    python results/controls-cpu/options/p2-contact-head/contact_accuracy.py RUN [RUN ...]

Prints per run the contact accuracy of sigmoid(logit) > 0.5, the accuracy at the onset (the
first predicted frame in contact of each window), the mean absolute indentation error (mm), and
those of the constant guesses (the split's majority contact and mean indentation). It reads
the checkpoint and data only (no files written).
"""

from __future__ import annotations

import sys

import jax
import numpy as np

from vtjax import data, model
from vtjax.eval import evaluation
from vtjax.run import rundata


def contact_outputs(workdir: str) -> tuple[np.ndarray, np.ndarray]:
    """(head outputs `[N, T-1, 2]`, targets `[N, T-1, 2]`) over the run's test windows."""
    opened = evaluation.open_split(workdir, out="/tmp/unused-contact-accuracy")
    config = opened.config
    iterator = rundata.split_iterator(config, opened.run_data, opened.split)
    outputs, targets = [], []
    for batch in iterator:
        trials = [opened.run_data.dataset.trials[iterator.trial_names[i]] for i in batch["trial"]]
        state = np.stack(
            [
                data.contact_targets(t)[s : s + config.data.seq_len]
                for t, s in zip(trials, batch["start"], strict=True)
            ]
        )
        _, aux = model.jit_rollout(
            opened.params,
            config,
            {k: batch[k] for k in ("vision", "tactile", "action")},
            context_frames=config.eval.context_frames,
            return_aux=("contact",),
        )
        outputs.append(np.asarray(aux["contact"]))
        targets.append(state[:, 1:])
    return np.concatenate(outputs), np.concatenate(targets)


def main(workdirs: list[str]) -> None:
    for workdir in workdirs:
        predicted, truth = contact_outputs(workdir)
        touching = truth[..., 0] > 0.5
        guessed = jax.nn.sigmoid(predicted[..., 0]) > 0.5
        majority = touching.mean() > 0.5
        onset = touching & ~np.concatenate([np.zeros_like(touching[:, :1]), touching[:, :-1]], 1)
        error = np.abs(predicted[..., 1] - truth[..., 1]).mean()
        baseline = np.abs(truth[..., 1].mean() - truth[..., 1]).mean()
        print(
            f"{workdir}: {truth.shape[0]} windows x {truth.shape[1]} steps; "
            f"contact accuracy {np.mean(guessed == touching):.3f} (majority guess "
            f"{np.mean(touching == majority):.3f}); at the onsets {np.mean(guessed[onset]):.3f} "
            f"of {int(onset.sum())}; indentation MAE {error:.4f} mm (mean guess {baseline:.4f} mm)"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
