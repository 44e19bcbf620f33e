"""A run: its directory and records (`rundir`), its data (`rundata`), opening and restoring it
(`restore`), its checkpoints (`checkpoint`), its lock (`lock`), the train state and the one
train step (`state`, `train_step`), and the device mesh it runs on (`distributed`).

The training loop is `vtjax.training`, one layer up: it validates through the evaluation.
docs/architecture.md draws the layers.
"""
