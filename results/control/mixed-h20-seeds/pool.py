"""Pools the mixed-scene benchmark over the vision + action model's training seeds.

Each seed's folder holds `cem_vision_action` on the same 10 episodes; the baselines come from
the first folder (they do not depend on the model). Intervals are the suite's 95 % crossed
bootstrap over model seeds and episodes (`vtjax.eval.stats`); comparisons are paired on the
same episodes, with the baseline's distance repeated for every seed.

    python results/control/mixed-h20-seeds/pool.py BASE_DIR SEED1_DIR SEED2_DIR > pooled.json
"""

import json
import pathlib
import sys

import numpy as np

from vtjax.eval import stats

LEARNED = "cem_vision_action"
SUCCESS_MM = 10.0  # the benchmark's --tolerance-mm


def finals(folder: pathlib.Path) -> dict[str, np.ndarray]:
    episodes = json.loads((folder / "episodes.json").read_text())
    return {name: np.array([e["distance_mm"][-1] for e in runs]) for name, runs in episodes.items()}


def main() -> int:
    folders = [pathlib.Path(f) for f in sys.argv[1:]]
    base = finals(folders[0])
    per_seed = np.stack([finals(f)[LEARNED] for f in folders])  # [seeds, episodes]
    seeds = per_seed.shape[0]
    out = {
        "seeds": len(folders),
        "episodes": int(per_seed.shape[1]),
        "per_seed_mean_mm": per_seed.mean(axis=1).round(2).tolist(),
        "goal_distance_mm": {
            LEARNED: stats.interval(per_seed).as_dict(),
            **{name: stats.interval(base[name]).as_dict() for name in base if name != LEARNED},
        },
        "success_rate": {
            LEARNED: stats.interval((per_seed <= SUCCESS_MM).astype(float)).as_dict(),
        },
        "paired": {},
    }
    for name in ("random", "scripted", "cem_true_world"):
        # improvement of the learned planner over the baseline: baseline - learned (mm)
        baseline = np.tile(base[name], (seeds, 1))
        gain = stats.improvement(per_seed, baseline, same_runs=True).as_dict()
        out["paired"][f"{LEARNED} vs {name}"] = {
            "difference_mm": gain,
            "ratio": float(per_seed.mean() / base[name].mean()),
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
