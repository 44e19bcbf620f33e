"""Evaluation of a trained run: `evaluation.evaluate(workdir, [Scores, Attribution, Explain])`
opens the run once and hands it to a list of evaluators. The rollouts it scores are
`ablations`; per-window scores `scores`; per-trial attribution `attribution`; pictures of the
CDNA head `explain`; metric names, labels and directions `metric_registry`; files `reports`
and `tensorboard`; intervals `stats`; the forecast of one recorded trial `forecast`.

docs/architecture.md draws the layers.
"""
