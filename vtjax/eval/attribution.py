"""What each input contributes to a trained model: per-trial scores under input ablations.

The `Attribution` evaluator (`vtjax.eval.evaluation`) reads the scores of the intact model and of
every ablation of `vtjax.eval.ablations` that applies (no condition, no action: those are left out):
`condition_zeroed`, `condition_shuffled`, `condition_other_trial`, `shuffled_action` and
`copy_last_frame`, all rolled out once on the same windows of a split. Every predicted frame is
scored with MAE, SSIM, PSNR, the moving-region MAE (`vtjax.metrics.moving_mask`) and, with
occlusion, the scores inside and outside the box. Scores are averaged per (trial, step) over the
trial's windows, then per trial over the steps: the per-trial numbers are the unit of the
intervals in `vtjax.eval.stats` (windows of one trial are correlated).

Writes `attribution.json` to the run's evaluation folder (`DIR/eval/` for the run's own split and
occlusion); its contract (read by `vtjax.suite`; "variants" are the ablations):

    {"split", "trials": [name], "windows": [per trial], "steps", "context_frames",
     "occluded", "target", "condition", "use_action", "checkpoint": {"kind", "step"},
     "variants": {ablation: {score: {"per_trial_step": [[value or null per step] per trial],
                                     "per_trial": [value or null per trial], "mean": value}}},
     "differences": {ablation: {score: {"mean", "low", "high", "seeds", "trials"}}},
     "definitions": {...}}

`differences` are the ablation's score minus the intact model's (positive MAE difference: the
ablation is worse, so the model uses what the ablation removes), with a bootstrap interval over
trials (`vtjax.eval.stats.improvement`, one seed).
"""

from __future__ import annotations

import json

import numpy as np

from vtjax.config import Config
from vtjax.eval import ablations as ablations_lib
from vtjax.eval import metric_registry, scores, stats
from vtjax.run import rundir

# The attribution (and the explanation pictures) run in a single process: they write their files
# without `distributed.on_main`. A multi-host run's CLIs print this instead.
SINGLE_PROCESS_ONLY = (
    "attribution skipped: it runs in a single process; score it with "
    "python evaluate.py --workdir {workdir}"
)
DEFINITIONS = {
    **scores.DEFINITIONS,
    **{name: ablations_lib.DEFINITIONS[name] for name in ablations_lib.CONDITION},
    "per_trial_step": "mean over a trial's windows of the score at that step (null: no window "
    "of the trial had the region)",
    "per_trial": "mean over steps of per_trial_step",
    "mean": "mean over trials of per_trial",
    "differences": "variant minus model per trial; mean and 95 % percentile-bootstrap interval "
    "over trials",
}


def per_trial(sums: scores.WeightedSums) -> dict:
    """`{variant: {score: {"per_trial_step", "per_trial", "mean"}}}` from sums grouped by trial
    (None where empty): the means per (trial, step), per trial over its steps, and over the
    trials."""
    out: dict = {}
    for (variant, name), per_step in sums.means().items():
        present = ~np.isnan(per_step).all(axis=1)
        trials = np.full(len(per_step), np.nan)
        trials[present] = np.nanmean(per_step[present], axis=1)
        out.setdefault(variant, {})[name] = {
            "per_trial_step": _nullable(per_step),
            "per_trial": _nullable(trials),
            "mean": float(np.nanmean(trials)) if present.any() else None,
        }
    return out


def _nullable(values: np.ndarray):
    if values.ndim > 1:
        return [_nullable(v) for v in values]
    return [None if np.isnan(v) else float(v) for v in values]


def _values(per_trial: list) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in per_trial], dtype=np.float64)


def differences(variants: dict) -> dict:
    """Per variant and score: variant minus model over the trials where both exist."""
    out: dict = {}
    for variant, by_score in variants.items():
        if variant == "model":
            continue
        for name, value in by_score.items():
            ablated = _values(value["per_trial"])
            intact = _values(variants["model"][name]["per_trial"])
            both = ~np.isnan(ablated) & ~np.isnan(intact)
            if not both.any():
                continue
            # The improvement of the model over the variant, lower-is-better: variant - model.
            gap = stats.improvement(intact[both], ablated[both])
            out.setdefault(variant, {})[name] = gap.as_dict()
    return out


class Attribution:
    """The evaluator of `attribution.json` (module doc): per-trial scores of every applicable
    ablation and their differences to the intact model."""

    name = "attribution"

    def __init__(self, ablations: tuple[str, ...]):
        self.ablations = ablations

    @classmethod
    def from_config(cls, config: Config, ablations: tuple[str, ...] | None = None):
        """All the ablations that apply to `config`'s model, or `ablations` among them."""
        valid = ablations_lib.applicable(config)
        chosen = valid if ablations is None else tuple(ablations)
        unknown = [name for name in chosen if name not in valid]
        if unknown:
            raise ValueError(f"ablations {unknown} do not apply to this model: {valid}")
        return cls(chosen)

    def run(self, opened, scored: scores.ScoredSplit) -> dict:
        config, names = opened.config, opened.names
        steps = config.data.seq_len - 1
        sums = scores.WeightedSums(len(names))
        windows = np.zeros(len(names), np.int64)
        for batch in scored.batches:
            # In sorted order, as jax.device_get always gave the report its ablations.
            chosen = {name: batch.scores[name] for name in sorted(self.ablations)}
            sums.add(chosen, batch.weights, batch.trial)
            np.add.at(windows, batch.trial[batch.weights > 0], 1)
        results = per_trial(sums)
        report = {
            "split": opened.split,
            "trials": names,
            "windows": windows.tolist(),
            "steps": steps,
            "context_frames": config.eval.context_frames,
            "occluded": config.data.occlude,
            "target": config.model.target,
            "condition": config.model.condition,
            "use_action": config.model.use_action,
            "checkpoint": {"kind": opened.kind, "step": opened.meta["step"]},
            "config": config.name,
            "variants": results,
            "differences": differences(results),
            "definitions": DEFINITIONS,
        }
        path = opened.destination / "attribution.json"
        try:
            rundir.write_atomically(path, json.dumps(report, indent=1))
        except OSError as err:
            raise rundir.write_error(path, err, "Free space or pass another --out.") from None
        return report


def format_table(report: dict, names: tuple[str, ...] = ("mae", "mae_moving")) -> str:
    """Markdown lines: per variant, the mean of each score in `names` and its difference to
    the intact model with the 95 % interval over trials."""
    header = "".join(f" {metric_registry.label(n)} | minus model (95 % CI) |" for n in names)
    lines = [
        f"attribution, {report['split']} split: {len(report['trials'])} trials, means over "
        "trials; minus model > 0 on MAE: the model uses what the variant removes",
        "| variant |" + header,
        "| --- |" + " --- | --- |" * len(names),
    ]
    for variant, by_score in report["variants"].items():
        cells = []
        for name in names:
            mean = by_score.get(name, {}).get("mean")
            gap = report["differences"].get(variant, {}).get(name)
            cells.append("n/a" if mean is None else f"{mean:.5f}")
            cells.append(
                "" if gap is None else f"{gap['mean']:+.5f} [{gap['low']:+.5f}, {gap['high']:+.5f}]"
            )
        lines.append(f"| {variant} | " + " | ".join(cells) + " |")
    return "\n".join(lines)
