"""Does per-sample normalisation (what the encoders' LayerNorms do) remove the imprint depth?
Leave-one-trial-out ridge R^2 of log a_roll from the in-contact tactile frame at the start of
each roll-out window, raw and with each frame standardised over (H, W, C).

    python normalised_probe.py DATASET   (the roll_out dataset folder, 60 trials at 32 px)
"""

import sys

import numpy as np

from vtjax import data

ds = data.load_dataset(sys.argv[1], 32, False, min_frames=15)
raw, target, group = [], [], []
for i, name in enumerate(ds.names):
    trial = ds.trials[name]
    for start in data.select_starts(trial, 15, 1, "before_separation", 2):
        f = trial.tactile[start].astype(np.float32) / 255
        raw.append(f.ravel())
        target.append(np.log(float(trial.meta["params"]["object"]["a_roll"])))
        group.append(i)
raw, target, group = np.asarray(raw), np.asarray(target), np.asarray(group)
normed = (raw - raw.mean(1, keepdims=True)) / raw.std(1, keepdims=True)


def r2(x, lam):
    pred = np.zeros_like(target)
    for held in set(group):
        fit = group != held
        mu, sd = x[fit].mean(0), x[fit].std(0) + 1e-6
        a = (x[fit] - mu) / sd
        b = target[fit] - target[fit].mean()
        dual = np.linalg.solve(a @ a.T + lam * np.eye(len(a)), b)
        pred[~fit] = ((x[~fit] - mu) / sd) @ (a.T @ dual) + target[fit].mean()
    return 1 - ((pred - target) ** 2).sum() / ((target - target.mean()) ** 2).sum()


print(f"frame std across windows: mean {raw.std(1).mean():.4f}, spread {raw.std(1).std():.4f}")
corr_std = np.corrcoef(raw.std(1), target)[0, 1]
corr_mean = np.corrcoef(raw.mean(1), target)[0, 1]
print(f"corr(frame std, log a_roll) {corr_std:.3f}; corr(frame mean, log a_roll) {corr_mean:.3f}")
for lam in (10.0, 100.0, 1000.0):
    print(
        f"ridge {lam:g}: R^2 raw {r2(raw, lam):.3f}, standardised per frame {r2(normed, lam):.3f}"
    )
