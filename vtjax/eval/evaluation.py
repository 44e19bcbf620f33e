"""The evaluation of a run: its best checkpoint and one split opened once, one pass that
rolls out and scores every window once per ablation, and a list of evaluators that each make
their part of the report from it (`Evaluator`; docs/architecture.md): `Scores` here,
`vtjax.eval.attribution.Attribution`, `vtjax.eval.explain.Explain`.

The evaluation protocol (docs/model.md, "Evaluation"): every window of the split is rolled
out with only its first `eval.context_frames` frames (1 by default, as in the paper) given as
ground truth; the other frames are the model's own predictions. Each predicted step k = 1..T-1
is scored with MAE, the moving-region MAE, SSIM and PSNR (`vtjax.metrics`), averaged over
windows, and the per-step values are averaged again for the means; the baselines of
`vtjax.eval.ablations` are scored on the same windows.

`evaluate()` restores the best checkpoint of a run (or, asked for, the latest) and, with the
`Scores` evaluator, writes `DIR/eval/` (or `DIR/eval-<split>[-occluded][-latest]/`):
metrics.json, per_step.csv, per_step.png, samples.png and one GIF per shown sample
(`vtjax.eval.reports`), and TensorBoard events of the scores and samples under
`DIR/tensorboard/` when `train.tensorboard` asks for them (`vtjax.eval.tensorboard`). On a
device mesh (`vtjax.run.distributed`) every process of the run scores the windows together
and process 0 alone writes and prints the report.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np
from jax.sharding import Mesh

from vtjax import config as config_lib
from vtjax import data
from vtjax.config import Config
from vtjax.eval import ablations as ablations_lib
from vtjax.eval import reports, scores, tensorboard
from vtjax.run import distributed, restore, rundata, rundir


def choose_samples(windows: np.ndarray, n: int) -> list[int]:
    """Indices of `n` windows to show from `windows` `[N, 2]` (trial index, start): the first
    window of each trial, then, for splits with fewer trials, windows spread evenly over the
    rest."""
    firsts = [int(i) for i in np.flatnonzero(np.diff(windows[:, 0], prepend=-1) != 0)][:n]
    others = [i for i in range(len(windows)) if i not in firsts]
    extra = n - len(firsts)
    if extra > 0 and others:
        count = min(extra, len(others))
        picks = np.linspace(0, len(others) - 1, count + 2)[1:-1].round().astype(int)
        firsts += [others[i] for i in picks]
    return sorted(set(firsts))


def output_dir(
    workdir: pathlib.Path, config: Config, split: str, occlude: bool, checkpoint: str | None = None
) -> pathlib.Path:
    """`DIR/eval/` for the run's own protocol; `DIR/eval-<split>[-occluded][-latest]/` when the
    split or the occlusion differs from the run's config or the latest checkpoint is asked for,
    so no variant overwrites another."""
    suffix = f"-{split}" if split != config.eval.split else ""
    if occlude and not config.data.occlude:
        suffix += "-occluded"
    if checkpoint == "latest":
        suffix += "-latest"
    return workdir / f"eval{suffix}"


CHECKPOINTS = (None, "best", "latest")


@dataclasses.dataclass(frozen=True)
class OpenedSplit:
    """A run's checkpoint (the best by default) with one split of its data, as an evaluation
    reads them."""

    params: Any
    config: Config  # the trained config with the evaluation's occlusion
    meta: dict
    kind: str  # "best"; "latest" when asked for or when no best checkpoint is intact
    split: str
    names: list[str]
    run_data: rundata.RunData
    destination: pathlib.Path  # the evaluation folder, checked writable
    workdir: pathlib.Path


def open_split(
    workdir: str | pathlib.Path,
    *,
    split: str | None = None,
    occlude: bool | None = None,
    out: str | pathlib.Path | None = None,
    data_root: str | pathlib.Path | None = None,
    mesh: Mesh | None = None,
    checkpoint: str | None = None,
) -> OpenedSplit:
    """Restores a checkpoint (onto `mesh`, if given) and sets up the data of one split: the
    run's own split and occlusion by default, the output folder `output_dir` picks (checked
    writable by process 0), and `data_root` for a dataset that moved since training.
    `checkpoint`: None for the best one (the latest when no best is intact), "best" or
    "latest" (the last step trained) for only that kind."""
    workdir = pathlib.Path(workdir)
    if checkpoint not in CHECKPOINTS:
        raise ValueError(f"checkpoint={checkpoint!r}: choose one of {CHECKPOINTS}")
    params, trained, meta, kind = restore.restore_best(workdir, kind=checkpoint, mesh=mesh)
    split = split or trained.eval.split
    occlude = trained.data.occlude if occlude is None else occlude
    config = config_lib.replace(trained, data={"occlude": occlude})
    names = meta["splits"][split]
    if not names:
        raise data.DataError(f"the {split} split of this run is empty: evaluate another --split")
    run_data = rundata.setup_data(
        config,
        data_root or meta["data_root"],
        meta["splits"],
        data.ActionStats.from_dict(meta["action_stats"]),
        moved_hint="If the dataset moved, pass its new folder: "
        f"python evaluate.py --workdir {workdir} --data PATH",
    )
    destination = pathlib.Path(out or output_dir(workdir, trained, split, occlude, checkpoint))
    distributed.on_main(lambda: rundir.writable(destination, "--out"))
    return OpenedSplit(
        params, config, meta, kind, split, list(names), run_data, destination, workdir
    )


class Evaluator(Protocol):
    """One part of an evaluation (docs/architecture.md): made by `from_config(config)` from the
    trained run's config; `run(opened, scored)` reads the opened run and the scores of the one
    pass over its split (`scores.ScoredSplit`, holding every ablation in `ablations`), writes
    its files under `opened.destination` and returns its part of the report."""

    name: str
    ablations: tuple[str, ...]

    @classmethod
    def from_config(cls, config: Config) -> Evaluator: ...

    def run(self, opened: OpenedSplit, scored: scores.ScoredSplit) -> dict: ...


class Scores:
    """The evaluator of metrics.json and its report (module doc): the model and its baselines,
    per step, averaged over the windows of the split."""

    name = "scores"
    ablations = ablations_lib.BASELINES

    @classmethod
    def from_config(cls, config: Config):
        return cls()

    def run(self, opened: OpenedSplit, scored: scores.ScoredSplit) -> dict:
        config, destination = opened.config, opened.destination
        results = scored.means(self.ablations)
        report = {
            **{name: results[name] for name in self.ablations},
            "definitions": {**scores.DEFINITIONS, "context_frames": config.eval.context_frames},
            "split": opened.split,
            "trials": list(opened.names),
            "windows": scored.windows,
            "steps": config.data.seq_len - 1,
            "checkpoint": {"kind": opened.kind, "step": opened.meta["step"]},
            "occluded": config.data.occlude,
            "target": config.model.target,
            "config": config.name,
        }

        def write() -> None:
            try:
                with rundir.replacing(destination) as staging:
                    reports.write_report(staging, report, scored.samples, config)
                if destination.resolve().parent == opened.workdir.resolve():
                    # Only folders of the run itself: an --out elsewhere may share a folder
                    # name with another protocol's and would mix their scores under one tag.
                    tensorboard.write_evaluation(
                        opened.workdir, config, report, scored.samples, destination.name
                    )
            except OSError as err:
                raise rundir.write_error(
                    destination, err, "Free space or pass another --out."
                ) from None
            print(reports.format_table(report))
            print(f"wrote {destination}/")

        distributed.on_main(write)
        return report


def evaluate(
    workdir: str | pathlib.Path,
    evaluators: Sequence[type[Evaluator]] = (Scores,),
    *,
    split: str | None = None,
    occlude: bool | None = None,
    out: str | pathlib.Path | None = None,
    data_root: str | pathlib.Path | None = None,
    mesh: Mesh | None = None,
    checkpoint: str | None = None,
) -> dict[str, dict]:
    """Evaluates a checkpoint of a run on a split: opens the run once (`open_split`; the best
    checkpoint unless `checkpoint` says "latest"), rolls out and scores every batch once per
    ablation that any of `evaluators` reads
    (`scores.score_split`), then runs each evaluator in order (the first may replace the
    evaluation folder; `Scores` does). `data_root` is where the run's dataset is now, when it
    moved since training. With a `mesh`, every process of the run must call this; the windows
    are scored through the mesh (None: on the default device). Returns `{evaluator name: its
    part}` (on every process)."""
    opened = open_split(
        workdir,
        split=split,
        occlude=occlude,
        out=out,
        data_root=data_root,
        mesh=mesh,
        checkpoint=checkpoint,
    )
    config = opened.config
    made = [evaluator.from_config(config) for evaluator in evaluators]
    wanted = {name for evaluator in made for name in evaluator.ablations}
    scored = scores.ScoredSplit([], 0, [])
    if wanted:
        iterator = rundata.split_iterator(config, opened.run_data, opened.split)
        scored = scores.score_split(
            opened.params,
            config,
            iter(iterator),
            context_frames=config.eval.context_frames,
            ablations=tuple(name for name in ablations_lib.ABLATIONS if name in wanted | {"model"}),
            trials=iterator.trials,
            shown=choose_samples(iterator.windows, config.eval.num_samples),
            trial_names=iterator.trial_names,
            total=len(iterator),
            label=f"eval {opened.split}",
            mesh=mesh,
        )
    return {evaluator.name: evaluator.run(opened, scored) for evaluator in made}
