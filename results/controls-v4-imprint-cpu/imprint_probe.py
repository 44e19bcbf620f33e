"""How well does one number per tactile frame tell a roll_out ball's hidden rolling resistance?

For each window the control keeps (in contact at its start, separating within two frames), one
number from the tactile frame at the window's start (or the largest over its first 3 frames),
and a leave-one-trial-out linear fit of log a_roll from it: R^2 and the correlation. Also the
RMS difference from the no-contact reference in and out of contact, and between neighbouring
trials' references.

    python imprint_probe.py DATASET   (a generator-version-4 roll_out set at 32 px)
"""

import sys

import numpy as np

from vtjax import data


def numbers(frames: np.ndarray, reference: np.ndarray) -> dict:
    """Candidate numbers per frame of `frames` `[T, H, W, 3]` in [0, 1]: `[T]` each."""
    grey = frames.mean(-1)
    flat = grey.reshape(len(grey), -1)
    difference = frames - reference
    return {
        "RMS difference from the reference": np.sqrt((difference**2).mean((1, 2, 3))),
        "mean squared difference from it": (difference**2).mean((1, 2, 3)),
        "mean absolute spatial gradient": np.abs(np.diff(grey, axis=1)).mean((1, 2))
        + np.abs(np.diff(grey, axis=2)).mean((1, 2)),
        "spatial standard deviation": flat.std(1),
        "mean intensity": flat.mean(1),
    }


def loto_r2(x: np.ndarray, y: np.ndarray, group: np.ndarray) -> float:
    """Leave-one-trial-out R^2 of the linear fit y ~ a x + b."""
    predicted = np.zeros_like(y)
    for held in np.unique(group):
        fit = group != held
        slope, intercept = np.polyfit(x[fit], y[fit], 1)
        predicted[~fit] = slope * x[~fit] + intercept
    return 1 - ((predicted - y) ** 2).sum() / ((y - y.mean()) ** 2).sum()


dataset = data.load_dataset(sys.argv[1], 32, False, min_frames=15)
rows, target, group, inside, outside, references = {}, [], [], [], [], []
for index, name in enumerate(dataset.names):
    trial = dataset.trials[name]
    reference = trial.tactile_ref.astype(np.float32) / 255
    references.append(reference)
    frames = trial.tactile.astype(np.float32) / 255
    rms = numbers(frames, reference)["RMS difference from the reference"]
    contact = np.asarray(trial.state["contact"]) > 0.5
    inside.append(rms[contact])
    outside.append(rms[~contact])
    for start in data.select_starts(trial, 15, 1, "before_separation", 2):
        for key, values in numbers(frames[start : start + 3], reference).items():
            rows.setdefault(key, []).append(values[0])
            rows.setdefault(key + ", held over 3 frames", []).append(values.max())
        target.append(np.log(float(trial.meta["params"]["object"]["a_roll"])))
        group.append(index)
y, g = np.asarray(target), np.asarray(group)
print(f"{len(y)} windows of {len(np.unique(g))} trials")
for key, values in rows.items():
    x = np.asarray(values)
    print(f"{key:52s} R^2 {loto_r2(x, y, g):+.2f}  correlation {np.corrcoef(x, y)[0, 1]:+.2f}")
inside, outside = np.concatenate(inside), np.concatenate(outside)
print(f"RMS from the reference in contact {inside.mean():.4f} +- {inside.std():.4f}, ", end="")
print(f"out of contact {outside.mean():.4f} +- {outside.std():.4f} (max {outside.max():.4f})")
between = [
    np.sqrt(((references[i] - references[i - 1]) ** 2).mean()) for i in range(len(references))
]
print(f"RMS between neighbouring trials' references {np.mean(between):.4f}")
