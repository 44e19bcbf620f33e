"""Recorded trials: the on-disk format, its validator, the window pipeline, the synthetic dataset.

See docs/data-format.md. The public names::

    ds = load_dataset(root, image_size=64)             # validate + decode (DataError on defects)
    splits = split_trials(ds)                          # splits.json, else seeded 40/15/5
    stats = action_stats(ds, splits["train"])          # train-only normalisation
    it = WindowIterator(ds, splits["train"], stats)    # seeded, resumable numpy batches
    synthesize(out_dir) / ensure_synthetic(cache_dir)  # the built-in synthetic dataset
"""

from .format import (
    DataError,
    Dataset,
    Problem,
    Report,
    Trial,
    load_dataset,
    validate,
)
from .pipeline import (
    ACTION_FORMS,
    ActionStats,
    WindowIterator,
    action_features,
    action_stats,
    box_mask,
    contact_targets,
    denormalize_actions,
    normalize_actions,
    select_starts,
    split_names,
    split_trials,
    window_starts,
)
from .synth import ensure_synthetic, synthesize

__all__ = [
    "ACTION_FORMS",
    "ActionStats",
    "DataError",
    "Dataset",
    "Problem",
    "Report",
    "Trial",
    "WindowIterator",
    "action_features",
    "action_stats",
    "box_mask",
    "contact_targets",
    "denormalize_actions",
    "ensure_synthetic",
    "load_dataset",
    "normalize_actions",
    "select_starts",
    "split_names",
    "split_trials",
    "synthesize",
    "validate",
    "window_starts",
]
