"""Information ceilings: the best error reachable with and without each input, on generated data.

The built-in generator knows every trial's hidden state. A predictor that knows part of it and
renders with the generator's own renderer, noise off, is an *oracle* for the inputs that reveal
that part. Per target sense four oracles are scored on the windows of a split that evaluation
scores (`data.select_starts`), exactly as evaluation scores a model (`eval.context_frames`
context frames, MAE and moving-region MAE against the recorded frames, the moving mask from
them):

- `full`: every parameter and the trial's own dynamics stream: the noise-free truth, so its
  error is the noise floor (the recorded frames' noise and LED flicker);
- `no_condition`: the part of the state the other sense reveals (`REVEALED`) drawn from the
  prior; `no_action`: the finger's motion profile drawn from the prior; `none`: both.

An oracle without some input predicts the posterior mean: `samples` prior draws of the
unrevealed parameters (`prior_worlds`, the generator's own `sample_params`), each simulated and
rendered noise-free, weighted per window by how well their state in the context frames agrees
with the truth's (`context_features`), the `keep` best of them averaged. Method, assumptions and
limits: docs/experiments.md, "Information ceilings". Recorded data has no ceilings.

`ceilings(config)` writes nothing; the CLI writes `ceilings.json`, whose `variants` have the
`per_trial` layout of `attribution.json`:

    {"split", "trials": [name], "windows": [per trial], "stride", "selection", "change_within",
     "steps", "context_frames", "target", "condition", "samples", "keep", "seed", "dataset",
     "variants": {oracle: {score: {"per_trial_step", "per_trial", "mean"}}},
     "gaps": {gap: {score: {"mean", "low", "high", "seeds", "trials"}}},
     "ess": {oracle: mean effective sample size}, "definitions": {...}}

    python -m vtjax.ceilings --config vision_tactile_action --set data.image_size=32 [--data DIR]
                             [--split test] [--samples 64] [--keep 8] [--seed 0] [--out DIR]
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import math
import multiprocessing
import pathlib
import sys
import time
from collections.abc import Sequence

import numpy as np

from vtjax import cli, metrics
from vtjax import config as config_lib
from vtjax import data as data_lib
from vtjax.config import Config
from vtjax.data import synth
from vtjax.data.synth import physics, tactile
from vtjax.eval import ablations, attribution, scores, stats
from vtjax.progress import Progress
from vtjax.run import rundata, rundir

STREAM = "dynamics_stream"  # the random stream of physics.simulate (stick-slip jitter, drift)
# Parameters that reach the frames only through the simulated state (sim, kin): the renderers
# never read them, so worlds differing only in these render equal states to equal frames.
DYNAMICS = ("object.mu", "object.mode", "object.a_roll")  # the object's hidden dynamics
SIMULATION_ONLY = frozenset({"motion", *DYNAMICS, STREAM})
UNRENDERED_STATE = ("actions",)  # kin's TCP readings (with encoder noise): not drawn in frames
SENSES = ("vision", "tactile")
# Per target sense, the parameters that each input reveals beyond the target's context frames
# (dotted paths into the params dict; STREAM is the dynamics stream). Everything else (scene,
# camera, sensor unit, object geometry and appearance, contact geometry, start pose) counts as
# revealed by the context frames.
REVEALED = {
    "vision": {
        # Touch: the contact state over time, hence the hidden dynamics behind it.
        "condition": (*DYNAMICS, STREAM),
        "action": ("motion",),
    },
    "tactile": {
        # Vision: the world motion of finger and object, hence the finger's motion, the object,
        # where it lies and how it moves.
        "condition": ("object", "contact", STREAM, "motion"),
        "action": ("motion",),
    },
}
# A tactile context frame with an imprint shows the object's shape, size, yaw and place on the
# gel: of these groups only the hidden dynamics stay unknown (in windows that start in contact).
IMPRINT_REVEALS = {"object": DYNAMICS, "contact": ()}
ORACLES = {
    "full": (),
    "no_condition": ("condition",),
    "no_action": ("action",),
    "none": ("condition", "action"),
}
# The oracle with an experiment's own inputs, by (condition used, action used).
OWN_ORACLE = {
    (True, True): "full",
    (False, True): "no_condition",
    (True, False): "no_action",
    (False, False): "none",
}
GAPS = {  # what an input is worth to a perfect model: (oracle without it, oracle with it)
    "condition_with_action": ("no_condition", "full"),
    "condition_without_action": ("none", "no_action"),
    "action_with_condition": ("no_action", "full"),
    "action_without_condition": ("none", "no_condition"),
}
SCORES = ("mae", "mae_moving")
DEFAULT_SAMPLES, DEFAULT_KEEP, DEFAULT_SEED = 64, 8, 0
# Leading word of the draws' seeds: SeedSequence pads its entropy with zeros, so (seed, index, 0)
# would otherwise give the very streams of the trial's own (seed, index).
DRAW_TAG = 0xCE11
# Kernel bandwidths of the context-frame agreement (docs/experiments.md says why these).
POSITION_MM, YAW_DEG, ROLL_RAD = 2.0, 2.0, 0.5
IMPRINT_RMS_MM = 0.01
DEFINITIONS = {
    "full": "every parameter and the dynamics stream of the trial, rendered noise-free: the "
    "noise floor of the recorded frames",
    "no_condition": "the condition sense's share of the state drawn from the prior",
    "no_action": "the motion profile drawn from the prior",
    "none": "both drawn from the prior",
    "copy_last_frame": "the last context frame, as evaluation scores it",
    "gaps": "oracle without the input minus oracle with it, per trial; mean and 95 % "
    "percentile-bootstrap interval over trials",
    "ess": "effective sample size 1 / sum(w^2) of the kept draws' weights, mean over windows",
    "per_trial": "mean over steps of the per-(trial, step) mean over the trial's windows",
}


class CeilingError(data_lib.DataError):
    """Data or settings that have no information ceiling."""


@dataclasses.dataclass(frozen=True)
class World:
    """What one trial's frames are rendered from: every sampled parameter (`params`, as in
    meta.json) and the seed of the stream `physics.simulate` draws its jitter and drift from."""

    params: dict
    stream: np.random.SeedSequence


@dataclasses.dataclass(frozen=True)
class Timing:
    """Frame count and rate of a generated dataset, its frame size (px) and its camera framing
    ("interaction" or "wide", `synth.physics.FRAMINGS`)."""

    frames: int
    fps: float
    size: int
    framing: str = "interaction"


def trial_stream(seed: int, index: int) -> np.random.SeedSequence:
    """The dynamics stream of trial `index` of dataset `seed` (`synth.trial_streams`)."""
    return synth.trial_streams(seed, index)[1]


def sampler_kind(params: dict) -> str:
    """The `sample_params` kind ("screw", "ball_small", ...) of a trial's params."""
    obj = params["object"]
    return "screw" if obj["kind"] == "screw" else f"ball_{obj['size']}"


def simulate(world: World, timing: Timing) -> tuple[dict, dict]:
    """(sim, kin) of a world, with the generator's own physics and kinematics."""
    rng = np.random.default_rng(world.stream)
    sim = physics.simulate(world.params, timing.frames, timing.fps, rng)
    return sim, physics.kinematics(world.params, sim, rng)


def prior_worlds(params: dict, index: int, timing: Timing, count: int, seed: int) -> list[World]:
    """`count` fresh draws of the generator's prior for a trial of this object kind, push
    direction and scene variant, with the dataset's framing and frame rate: `sample_params` and
    a dynamics stream, from the seed (DRAW_TAG, seed, index, j)."""
    out = []
    for j in range(count):
        param_seed, stream = np.random.SeedSequence([DRAW_TAG, seed, index, j]).spawn(2)
        drawn = physics.sample_params(
            np.random.default_rng(param_seed),
            sampler_kind(params),
            params["axis"],
            params["direction"],
            timing.frames,
            framing=timing.framing,
            variant=params.get("variant", "push"),
            fps=timing.fps,
        )
        out.append(World(drawn, stream))
    return out


def compose(truth: World, draw: World, hidden: Sequence[str]) -> World:
    """`truth` with the `hidden` paths (and the stream, if STREAM is among them) from `draw`."""
    params, stream = copy.deepcopy(truth.params), truth.stream
    for path in hidden:
        if path == STREAM:
            stream = draw.stream
            continue
        *parents, leaf = path.split(".")
        source, target = draw.params, params
        for key in parents:
            source, target = source[key], target[key]
        if leaf in source:  # e.g. a_roll exists for balls only
            target[leaf] = copy.deepcopy(source[leaf])
    return World(params, stream)


def hidden_paths(target: str, oracle: str, imprint: bool = False) -> tuple[str, ...]:
    """The params paths an oracle draws from the prior, for predicting `target`: those the
    missing inputs reveal and the present ones do not. `imprint`: the tactile context frames
    show contact (IMPRINT_REVEALS)."""
    missing = ORACLES[oracle]
    known = {p for part, paths in REVEALED[target].items() if part not in missing for p in paths}
    hidden = []
    for path in (p for part in missing for p in REVEALED[target][part]):
        expanded = (
            IMPRINT_REVEALS.get(path, (path,)) if imprint and target == "tactile" else (path,)
        )
        hidden += [p for p in expanded if p not in known and p not in hidden]
    return tuple(hidden)


class CleanFrames:
    """Noise-free frames `[S, S, 3]` uint8 of one sense of one simulated world, rendered with
    the generator's per-frame renderers (`synth.tactile_frame`, `synth.vision_frame`, with
    `synth.NoNoise`) on demand and kept.

    Worlds that differ only in SIMULATION_ONLY parameters may pass one `shared` dict: a frame is
    then rendered once per distinct simulated state (every per-frame value of sim and kin but
    UNRENDERED_STATE).
    """

    def __init__(self, sense: str, params: dict, sim: dict, kin: dict, size: int, shared=None):
        self.sense, self.params, self.sim, self.kin, self.size = sense, params, sim, kin, size
        self._frames: dict = {} if shared is None else shared
        self._shared = shared is not None
        self._frame_count = len(sim["pen"])

    def _state_key(self, k: int) -> tuple:
        parts = []
        for source in (self.sim, self.kin):
            for name in sorted(set(source) - set(UNRENDERED_STATE)):
                value = np.asarray(source[name])
                at_k = value[k] if value.ndim and len(value) == self._frame_count else value
                parts.append(np.ascontiguousarray(at_k).tobytes())
        return tuple(parts)

    def _static(self):
        """The per-world part of the renderers: the tactile background or the vision view."""
        if "static" not in self._frames:
            if self.sense == "tactile":
                self._frames["static"] = tactile.background(self.size, self.params["tactile"])
            else:
                self._frames["static"] = synth.vision_view(self.params, self.size)
        return self._frames["static"]

    def frame(self, k: int) -> np.ndarray:
        key = self._state_key(k) if self._shared else k
        if key not in self._frames:
            self._frames[key] = self._render(k)
        return self._frames[key]

    def _render(self, k: int) -> np.ndarray:
        if self.sense == "tactile":
            args = (self.params, self.sim, self.kin, self.size, k)
            return synth.tactile_frame(self._static(), *args, synth.NoNoise())
        return synth.vision_frame(self._static(), self.params, self.kin, k, synth.NoNoise())[0]

    def window(self, start: int, length: int) -> np.ndarray:
        """Frames start .. start + length - 1 as `[length, S, S, 3]` float32 in [0, 1]."""
        frames = [self.frame(k) for k in range(start, start + length)]
        return np.stack(frames).astype(np.float32) / np.float32(255)


def context_features(sense: str, params: dict, sim: dict, kin: dict, size: int, k: int):
    """What a perfect observer reads off the context frame k of `sense`, in kernel bandwidths
    (draws are weighted by exp(-|f - f_true|^2 / 2)): `[F]` float64.

    Vision: the finger's and the object's positions on the table, the object's yaw and the
    rolling angle; not the gel's sub-millimetre indentation, which the camera does not resolve
    (the roll_out scene hides its a_roll there). Touch: the imprint height map (RMS difference).
    """
    if sense == "tactile":
        height = synth.tactile_height(params, sim, kin, size, k)
        flat = np.zeros(size * size) if height is None else height.ravel().astype(np.float64)
        return flat / (IMPRINT_RMS_MM * size)
    return np.concatenate(
        [
            kin["body"][k, :2] * 1000.0 / POSITION_MM,
            kin["centre"][k, :2] * 1000.0 / POSITION_MM,
            [math.degrees(kin["obj_yaw"][k]) / YAW_DEG],
            [sim["roll"][k] / ROLL_RAD],
        ]
    )


def kernel_weights(
    truth: np.ndarray, draws: np.ndarray, start: int, context: int, keep: int
) -> tuple[np.ndarray, np.ndarray]:
    """Indices and normalised weights of the `keep` draws that best agree with the truth on the
    context frames start .. start + context - 1; `truth` `[T, F]`, `draws` `[M, T, F]`."""
    frames = slice(start, start + context)
    log_w = -0.5 * np.sum((draws[:, frames] - truth[None, frames]) ** 2, axis=(1, 2))
    best = np.argsort(-log_w, kind="stable")[:keep]
    w = np.exp(log_w[best] - log_w[best].max())
    return best, w / w.sum()


class DrawPool:
    """Prior draws with the `hidden` paths taken from them (the rest from the truth), simulated:
    their frames (`CleanFrames`) and context features `[M, observed, F]`."""

    def __init__(self, target, truth: World, timing: Timing, hidden, draws, observed: int):
        shared = {} if SIMULATION_ONLY.issuperset(hidden) else None
        self.frames, features = [], []
        for draw in draws:
            world = compose(truth, draw, hidden)
            sim, kin = simulate(world, timing)
            self.frames.append(CleanFrames(target, world.params, sim, kin, timing.size, shared))
            features.append(
                [
                    context_features(target, world.params, sim, kin, timing.size, k)
                    for k in range(observed)
                ]
            )
        self.features = np.asarray(features)


class TrialOracle:
    """One oracle (an ORACLES name) for one trial: `predict(start, length, context)` gives its
    frames. `observed` is how many leading frames can be context frames (default: all)."""

    def __init__(
        self,
        target: str,
        truth: World,
        timing: Timing,
        oracle: str,
        draws: Sequence[World],
        keep: int,
        observed: int | None = None,
    ):
        self.target, self.truth_world, self.timing = target, truth, timing
        self.oracle, self.draws, self.keep = oracle, draws, keep
        self.observed = timing.frames if observed is None else observed
        sim, kin = simulate(truth, timing)
        self.truth_sim = sim
        self.truth = CleanFrames(target, truth.params, sim, kin, timing.size)
        self.truth_features = np.stack(
            [
                context_features(target, truth.params, sim, kin, timing.size, k)
                for k in range(self.observed)
            ]
        )
        self._pools: dict[tuple, DrawPool] = {}

    def pool(self, hidden: tuple[str, ...]) -> DrawPool:
        if hidden not in self._pools:
            self._pools[hidden] = DrawPool(
                self.target, self.truth_world, self.timing, hidden, self.draws, self.observed
            )
        return self._pools[hidden]

    def predict(self, start: int, length: int, context: int) -> tuple[np.ndarray, float]:
        """Frames start + 1 .. start + length - 1 `[length - 1, S, S, 3]` float32 in [0, 1]
        given the first `context` frames, and the effective sample size of the mixture."""
        imprint = bool(np.any(self.truth_sim["contact"][start : start + context]))
        hidden = hidden_paths(self.target, self.oracle, imprint)
        if not hidden:
            return self.truth.window(start + 1, length - 1), 1.0
        pool = self.pool(hidden)
        best, w = kernel_weights(self.truth_features, pool.features, start, context, self.keep)
        mixture = sum(
            wi * pool.frames[i].window(start + 1, length - 1) for i, wi in zip(best, w, strict=True)
        )
        return mixture.astype(np.float32), float(1.0 / np.sum(w**2))


def window_scores(prediction: np.ndarray, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Scores of predictions `[B, T-1, H, W, C]` against recorded windows `[B, T, H, W, C]`, as
    evaluation computes them: `{"mae", "mae_moving", "mae_moving_n"}` each `[B, T-1]`."""
    truth = frames[:, 1:]
    moving = metrics.moving_mask(frames)
    has_moving = np.any(np.asarray(moving) > 0, axis=(1, 2, 3, 4))
    return {
        "mae": np.asarray(metrics.mae(prediction, truth)),
        "mae_moving": np.asarray(metrics.masked_mae(prediction, truth, moving)),
        "mae_moving_n": np.broadcast_to(has_moving[:, None], truth.shape[:2]).astype(np.float32),
    }


def read_dataset_meta(root: pathlib.Path) -> dict:
    """`root/dataset.json`, or a DataError that names it."""
    path = root / "dataset.json"
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise data_lib.DataError(
            f"{path}: cannot read the dataset description ({err}). Fix: pass a dataset folder "
            "(--data) or a config whose data is generated."
        ) from None
    if not isinstance(meta, dict):
        raise data_lib.DataError(f"{path}: not a JSON object. Fix: pass a dataset folder.")
    return meta


def generator_timing(dataset_meta: dict, root, image_size: int) -> Timing:
    """The generated dataset's frames, rate and size; CeilingError for recorded data."""
    generator = dataset_meta.get("generator")
    if not isinstance(generator, dict) or generator.get("name") != synth.GENERATOR:
        raise CeilingError(
            f"{root}/dataset.json: recorded data has no information ceilings (its field "
            f"'generator' is not {synth.GENERATOR!r}): ceilings need the hidden state that only "
            "the built-in generator knows. Fix: compute ceilings on a synthetic dataset."
        )
    if generator.get("version") != synth.GENERATOR_VERSION:
        raise CeilingError(
            f"{root}/dataset.json: generator version {generator.get('version')} is not this "
            f"code's {synth.GENERATOR_VERSION}, whose renderer would not reproduce the frames. "
            "Fix: regenerate the dataset with this code."
        )
    if int(generator["size"]) != image_size:
        raise CeilingError(
            f"{root}/dataset.json: generated at {generator['size']} px, but data.image_size="
            f"{image_size}; ceilings render at the generated size. Fix: set data.image_size="
            f"{generator['size']}."
        )
    return Timing(
        int(generator["frames"]),
        float(generator["fps"]),
        int(generator["size"]),
        str(generator.get("framing", "interaction")),
    )


def trial_world(trial: data_lib.Trial, seed: int) -> World:
    """The true world of a generated trial: meta.json's params and index."""
    meta = trial.meta
    if not isinstance(meta.get("params"), dict) or "index" not in meta:
        raise CeilingError(
            f"{trial.path}/meta.json: no 'params' and 'index', so this trial's hidden state is "
            "unknown (recorded data has no information ceilings). Fix: compute ceilings on a "
            "synthetic dataset."
        )
    return World(meta["params"], trial_stream(seed, int(meta["index"])))


@dataclasses.dataclass(frozen=True)
class TrialJob:
    """One trial's share of a ceilings run (picklable, for worker processes)."""

    trial: int  # index into the split's trials
    truth: World
    index: int  # the trial's index in the generator (its seeds)
    recorded: np.ndarray  # [T, S, S, 3] uint8 frames of the target sense
    target: str
    timing: Timing
    starts: tuple[int, ...]
    seq_len: int
    context: int
    samples: int
    keep: int
    seed: int


def trial_scores(job: TrialJob, draw_source=None) -> tuple[dict, dict]:
    """`{oracle: {score: [W, T-1]}}` over the job's windows (copy-last-frame included) and
    `{oracle: [W]}` effective sample sizes."""
    draw_source = draw_source or prior_worlds
    draws = draw_source(job.truth.params, job.index, job.timing, job.samples, job.seed)
    frames = np.stack([job.recorded[s : s + job.seq_len] for s in job.starts])
    frames = frames.astype(np.float32) / np.float32(255)
    out, ess = {}, {}
    observed = max(job.starts) + job.context
    for name in ORACLES:
        oracle = TrialOracle(job.target, job.truth, job.timing, name, draws, job.keep, observed)
        predicted = [oracle.predict(s, job.seq_len, job.context) for s in job.starts]
        out[name] = window_scores(np.stack([p for p, _ in predicted]), frames)
        ess[name] = [size for _, size in predicted]
    out["copy_last_frame"] = window_scores(ablations.copy_last_frame(frames, job.context), frames)
    return out, ess


def ceilings(
    config: Config,
    *,
    split: str = "test",
    root: str | pathlib.Path | None = None,
    samples: int = DEFAULT_SAMPLES,
    keep: int = DEFAULT_KEEP,
    seed: int = DEFAULT_SEED,
    workers: int = 1,
    draw_source=None,
    progress: bool = True,
) -> dict:
    """Every oracle of `config.model.target` (the other sense as the condition) scored on the
    windows of `split` of the run's data (`root`: another dataset folder) that evaluation
    scores, cut and selected as it does (`data.select_starts`: data.stride, data.windows); the
    report of the module docstring. `draw_source(params, index, timing, count, seed) ->
    [World]` replaces `prior_worlds` (tests inject hand-made draws; with `workers` > 1 it must
    be picklable)."""
    if config.data.occlude:
        raise CeilingError(
            "data.occlude=true: ceilings model unoccluded context frames only. Fix: set "
            "data.occlude=false."
        )
    if not 1 <= keep <= samples:
        raise CeilingError(f"keep={keep} must be in 1..samples={samples}: pass another --keep")
    target = config.model.target
    condition = next(s for s in SENSES if s != target)
    root = pathlib.Path(root) if root else rundata.dataset_root(config)
    dataset_meta = read_dataset_meta(root)
    timing = generator_timing(dataset_meta, root, config.data.image_size)
    run_data = rundata.setup_data(config, root)
    names = run_data.splits[split]
    d, context = config.data, config.eval.context_frames
    gen_seed = int(dataset_meta["generator"]["seed"])
    jobs = []
    for i, name in enumerate(names):
        trial = run_data.dataset.trials[name]
        truth = trial_world(trial, gen_seed)
        starts = tuple(
            data_lib.select_starts(trial, d.seq_len, d.stride, d.windows, d.change_within)
        )
        if not starts:  # data.windows keeps none of this trial's windows: evaluation skips it
            continue
        recorded = getattr(trial, target)
        jobs.append(
            TrialJob(
                i,
                truth,
                int(trial.meta["index"]),
                recorded,
                target,
                timing,
                starts,
                d.seq_len,
                context,
                samples,
                keep,
                seed,
            )
        )
    windows = {job.trial: len(job.starts) for job in jobs}
    sums = scores.WeightedSums(len(names))
    ess: dict[str, list] = {name: [] for name in ORACLES}
    score = functools.partial(trial_scores, draw_source=draw_source)
    bar = Progress(len(jobs), f"ceilings {split}", unit="trials") if progress else None
    pool = None
    if workers > 1:
        pool = multiprocessing.get_context("spawn").Pool(workers)
        results = pool.imap(score, jobs)
    else:
        results = map(score, jobs)
    try:
        for done, (job, (by_oracle, sizes)) in enumerate(zip(jobs, results, strict=True), start=1):
            trial = np.full(len(job.starts), job.trial)
            sums.add(by_oracle, np.ones(len(job.starts)), trial)
            for name, values in sizes.items():
                ess[name].extend(values)
            if bar is not None:
                bar.update(done, force=done == len(jobs))
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
        if bar is not None:
            bar.close()
    variants = attribution.per_trial(sums)
    return {
        "split": split,
        "trials": names,
        "windows": [windows.get(i, 0) for i in range(len(names))],
        "stride": d.stride,
        "selection": d.windows,
        "change_within": d.change_within,
        "steps": d.seq_len - 1,
        "context_frames": context,
        "target": target,
        "condition": condition,
        "samples": samples,
        "keep": keep,
        "seed": seed,
        "dataset": str(run_data.root),
        "variants": variants,
        "gaps": gaps(variants),
        "ess": {name: float(np.mean(v)) for name, v in ess.items()},
        "definitions": DEFINITIONS,
    }


def _per_trial(variants: dict, oracle: str, score: str) -> np.ndarray:
    values = variants[oracle][score]["per_trial"]
    return np.array([np.nan if v is None else v for v in values], dtype=np.float64)


def gaps(variants: dict) -> dict:
    """Per gap and score: oracle without the input minus oracle with it, paired over trials."""
    out: dict = {}
    for gap, (without, with_) in GAPS.items():
        for score in SCORES:
            a, b = _per_trial(variants, with_, score), _per_trial(variants, without, score)
            both = ~np.isnan(a) & ~np.isnan(b)
            if both.any():
                out.setdefault(gap, {})[score] = stats.improvement(
                    a[both], b[both], same_runs=True
                ).as_dict()
    return out


def ceiling_rows(report: dict, condition_used: bool, use_action: bool) -> dict:
    """The reference rows of one experiment: the oracle with its own inputs, what a perfect
    model gains from its condition sense and from action (with the other input as in the
    experiment), and copy-last-frame, each `{score: mean}` (gaps with their intervals)."""
    means = {
        name: {score: report["variants"][name][score]["mean"] for score in SCORES}
        for name in (*ORACLES, "copy_last_frame")
    }
    return {
        "oracle": OWN_ORACLE[(condition_used, use_action)],
        "scores": means[OWN_ORACLE[(condition_used, use_action)]],
        "oracles": means,
        "condition_gap": report["gaps"][
            "condition_" + ("with" if use_action else "without") + "_action"
        ],
        "action_gap": report["gaps"][
            "action_" + ("with" if condition_used else "without") + "_condition"
        ],
    }


def recovered_share(oracle_gap: float, model_without: float, model_with: float) -> float | None:
    """The share of a perfect model's gain from an input that a trained model recovers:
    (model's error without the input - with it) / oracle gap; None when the oracle gains
    nothing (gap <= 0)."""
    if oracle_gap <= 0:
        return None
    return (model_without - model_with) / oracle_gap


def format_table(report: dict) -> str:
    """Markdown: each oracle's mean MAE and moving-region MAE, then the gaps."""
    lines = [
        f"information ceilings, {report['target']} target, {report['split']} split: "
        f"{len(report['trials'])} trials, {sum(report['windows'])} windows, "
        f"{report['samples']} prior draws, {report['keep']} kept per window",
        "| oracle | MAE | moving MAE | ESS |",
        "| --- | --- | --- | --- |",
    ]
    for name, by_score in report["variants"].items():
        cells = [
            f"{by_score[s]['mean']:.5f}" if by_score[s]["mean"] is not None else "n/a"
            for s in SCORES
        ]
        size = report["ess"].get(name)
        lines.append(
            f"| {name} | " + " | ".join(cells) + f" | {'' if size is None else f'{size:.1f}'} |"
        )
    lines += ["", "| gap | MAE | moving MAE |", "| --- | --- | --- |"]
    for gap, by_score in report["gaps"].items():
        cells = [
            f"{g['mean']:+.5f} [{g['low']:+.5f}, {g['high']:+.5f}]"
            for g in (by_score[s] for s in SCORES)
        ]
        lines.append(f"| {gap} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description="Information ceilings of a generated dataset.")
    parser.add_argument("--config", required=True, help="experiment config (its data and eval)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="overrides")
    parser.add_argument("--data", help="dataset folder (default: the config's)")
    parser.add_argument("--split", default="test", choices=("train", "val", "test"))
    parser.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="prior draws")
    parser.add_argument("--keep", type=int, default=DEFAULT_KEEP, help="draws kept per window")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the draws")
    parser.add_argument("--workers", type=int, default=1, help="processes (one trial each)")
    parser.add_argument("--out", help="folder for ceilings.json (default: print only)")
    return parser.parse_args(argv)


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    started = time.perf_counter()
    config = config_lib.load(args.config, args.set)
    report = ceilings(
        config,
        split=args.split,
        root=args.data,
        samples=args.samples,
        keep=args.keep,
        seed=args.seed,
        workers=args.workers,
    )
    print(format_table(report))
    print(f"{time.perf_counter() - started:.1f} s")
    if args.out:
        path = pathlib.Path(args.out) / "ceilings.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        rundir.write_atomically(path, json.dumps(report, indent=1))
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
