"""Where copy-last-frame's tactile error sits, and how much of it a CDNA step can express.

    python results/tactile-protocol/regimes.py DATASET RUN/eval/attribution.json

DATASET is a synthetic dataset folder (trial_NNN/ with state.csv, tactile/*.png); the test trials
are those the run was scored on. For every 15-frame window with a moving pixel (max over the
window of |x_t - x_0| > 8/255 in any channel, `vtjax.metrics.moving_mask`), the window's regime
is read from state.csv's `contact` column, and copy-last-frame's moving-region MAE (frame 0
copied to steps 1..14) is attributed to it. For one step x_t -> x_{t+1} at a contact onset, any
CDNA output channel is a convex combination of x_t's 5x5 neighbourhood (zero padding), so the
part of |x_{t+1} - x_t| outside [min, max] of that neighbourhood is error no CDNA step avoids.
"""

import csv
import json
import pathlib
import sys

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

WINDOW, THRESHOLD = 15, 8 / 255


def frames(trial: pathlib.Path) -> np.ndarray:
    """`[F, H, W, 3]` tactile frames in [0, 1]."""
    paths = sorted((trial / "tactile").glob("*.png"))
    return np.stack([cv2.imread(str(p))[..., ::-1] / 255.0 for p in paths])


def contact(trial: pathlib.Path) -> np.ndarray:
    with open(trial / "state.csv") as file:
        return np.array([int(float(row["contact"])) for row in csv.DictReader(file)])


def regime(c: np.ndarray) -> str:
    if c[0] == 0 and c[1:].any():
        return "contact onset in the window"
    if c[0] == 1 and not c[1:].all():
        return "contact loss in the window"
    return "contact throughout" if c.all() else "no contact"


def main(dataset: str, attribution: str) -> None:
    root = pathlib.Path(dataset)
    trials = json.loads(pathlib.Path(attribution).read_text())["trials"]
    errors: dict[str, list[float]] = {}
    onset_copy, onset_outside = [], []
    for name in trials:
        x, c = frames(root / name), contact(root / name)
        for start in range(len(x) - WINDOW + 1):
            window = x[start : start + WINDOW]
            moving = np.abs(window - window[0]).max(axis=(0, 3)) > THRESHOLD
            if moving.any():
                error = np.abs(window[1:] - window[0]).mean(axis=3)[:, moving].mean()
                errors.setdefault(regime(c[start : start + WINDOW]), []).append(error)
        padded = np.pad(x, ((0, 0), (2, 2), (2, 2), (0, 0)))
        neighbourhood = sliding_window_view(padded, (5, 5), axis=(1, 2))
        low, high = neighbourhood.min(axis=(-2, -1)), neighbourhood.max(axis=(-2, -1))
        for t in np.flatnonzero((c[:-1] == 0) & (c[1:] == 1)):
            change = np.abs(x[t + 1] - x[t])
            moving = change.max(axis=2) > THRESHOLD
            if not moving.any():  # a first touch too light to show
                continue
            outside = np.maximum(low[t] - x[t + 1], 0) + np.maximum(x[t + 1] - high[t], 0)
            onset_copy.append(change.mean(axis=2)[moving].mean())
            onset_outside.append(outside.mean(axis=2)[moving].mean())
    windows = sum(len(v) for v in errors.values())
    total = sum(sum(v) for v in errors.values())
    print(f"{len(trials)} test trials, {windows} windows with a moving pixel")
    print("| regime | windows | copy-last-frame moving-region MAE | share of its summed error |")
    print("| --- | --- | --- | --- |")
    for name, values in sorted(errors.items(), key=lambda item: -len(item[1])):
        print(
            f"| {name} | {len(values)} ({len(values) / windows:.0%}) | {np.mean(values):.4f} "
            f"| {sum(values) / total:.0%} |"
        )
    share = np.mean(onset_outside) / np.mean(onset_copy)
    print(
        f"contact onsets that show: {len(onset_copy)}; one-step change on the moving pixels "
        f"{np.mean(onset_copy):.4f}, of which outside the 5x5 range of the previous frame "
        f"{np.mean(onset_outside):.4f} ({share:.0%})"
    )


if __name__ == "__main__":
    main(*sys.argv[1:])
