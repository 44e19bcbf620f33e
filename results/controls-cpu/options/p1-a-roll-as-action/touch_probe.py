"""How readable is a_roll in P1's 32 px tactile frames? For each change_within=2 window, the
tactile frame at the window's start (in contact) and that frame minus the trial's no-contact
reference: a one-number statistic, and a leave-one-trial-out ridge probe of log a_roll from the
pixels.

    python touch_probe.py DATASET   (the roll_out dataset folder, 60 trials at 32 px)
"""

import sys

import numpy as np

from vtjax import data

ds = data.load_dataset(sys.argv[1], 32, False, min_frames=15)
raw, diff, target, group = [], [], [], []
for i, name in enumerate(ds.names):
    trial = ds.trials[name]
    reference = trial.tactile_ref.astype(np.float32) / 255
    for start in data.select_starts(trial, 15, 1, "before_separation", 2):
        frame = trial.tactile[start].astype(np.float32) / 255
        raw.append(frame.ravel())
        diff.append((frame - reference).ravel())
        target.append(np.log(float(trial.meta["params"]["object"]["a_roll"])))
        group.append(i)
raw, diff, target, group = map(np.asarray, (raw, diff, target, group))
imprint = np.abs(diff).mean(axis=1)
spread = np.abs(raw - raw.mean(0)).mean() / raw.mean()
print(f"windows {len(target)}, trials {len(set(group))}")
print(f"mean |frame - reference| {imprint.mean():.4f}; windows differ by {spread:.4f} of the mean")
print(f"corr(mean |frame - reference|, log a_roll) = {np.corrcoef(imprint, target)[0, 1]:.3f}")


def leave_one_trial_out_r2(x: np.ndarray, lam: float) -> float:
    prediction = np.zeros_like(target)
    for held in set(group):
        fit = group != held
        mean, std = x[fit].mean(0), x[fit].std(0) + 1e-6
        a = (x[fit] - mean) / std
        b = target[fit] - target[fit].mean()
        dual = np.linalg.solve(a @ a.T + lam * np.eye(len(a)), b)
        prediction[~fit] = ((x[~fit] - mean) / std) @ (a.T @ dual) + target[fit].mean()
    residual = ((prediction - target) ** 2).sum()
    return 1 - residual / ((target - target.mean()) ** 2).sum()


# each frame standardised over (H, W, C), as the encoders' LayerNorms do
standardised = (raw - raw.mean(1, keepdims=True)) / raw.std(1, keepdims=True)
for lam in (1.0, 10.0, 100.0, 1000.0):
    r2_raw, r2_diff = leave_one_trial_out_r2(raw, lam), leave_one_trial_out_r2(diff, lam)
    r2_standardised = leave_one_trial_out_r2(standardised, lam)
    print(
        f"ridge {lam:g}: leave-one-trial-out R^2 raw {r2_raw:.3f}, minus reference "
        f"{r2_diff:.3f}, standardised per frame {r2_standardised:.3f}"
    )
