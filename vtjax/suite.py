"""The paper's experiments as data: train and evaluate every (config, seed), then report.

    python -m vtjax.suite run paper --out results/cpu [--seeds 0,1,2] [--only table3,table4]
                                    [--scale cpu|paper] [--set section.key=value ...] [--no-wait]
                                    [--no-ceilings]
    python -m vtjax.suite report results/cpu

A suite file (`configs/suites/NAME.json`, docs/experiments.md) holds:

- `scales`: per scale, the folder of the experiment configs (relative to the suite file) and the
  overrides that make the scale (`--scale cpu` is the default);
- `seeds`: the default training seeds (`train.seed`);
- `groups`: per table or figure, the configs it compares, its evaluation protocols ("default" =
  the run's own protocol, "occluded" = the same runs scored with the contact box occluded), the
  metrics of its table and whether it draws a per-step figure;
- `findings`: claims made of paired comparisons (config A better than config B on a metric, in
  an evaluation protocol), judged by `vtjax.stats`;
- `protocol`: the checks that the scale lets the findings show (the proposed model's gain over
  copy-last-frame and over its shuffled-action baseline);
- `controls`: positive controls, each a pair of configs of one group that differ by one input
  (`sense`), reported in `OUT/report/controls.json` against the information ceiling;
- `ceilings`: the settings of the information ceilings (`vtjax.ceilings`), or false for none.

Every (config, seed) is an ordinary run directory `OUT/runs/<config>-seed<k>/` trained with
`vtjax.training.train` (which resumes from the latest checkpoint), evaluated with
`vtjax.evaluation.evaluate` and scored per trial (`vtjax.attribution.Attribution`). A run is
finished when `OUT/runs/<name>/suite-run.json` exists; finished runs are skipped, unfinished ones
resumed, so the suite can be killed at any moment and rerun. `OUT/suite.json` records the suite,
scale, seeds and overrides; a rerun with other settings is refused. The report (`OUT/report/`)
is rebuilt from the finished runs alone and says which are missing.

Several processes may run one suite on one OUT at once (on one machine or several sharing a file
system): each run is executed under its run directory's lock, so each is trained by one
process and the others skip it (`work_through`); suite.json and the report are updated under
OUT's shared lock. docs/experiments.md gives the commands.

Once every run is finished, each group's information ceilings (the oracles of `vtjax.ceilings`)
are computed once, under the lock of `OUT/ceilings/<group>/`, and cached in its
`ceilings.json`; the report reads that cache only. Recorded data has no ceilings: the cache
says so and the report prints it.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import pathlib
import socket
import sys
import time

import numpy as np

from vtjax import (
    ablations,
    attribution,
    ceilings,
    cli,
    evaluation,
    lock,
    metric_registry,
    stats,
    training,
)
from vtjax import config as config_lib
from vtjax import data as data_lib
from vtjax import run as run_lib
from vtjax.config import Config
from vtjax.errors import VtjaxError
from vtjax.progress import clock

SUITES_DIR = pathlib.Path(__file__).resolve().parent.parent / "configs" / "suites"
SUITE_KEYS = {
    "description",
    "seeds",
    "scales",
    "groups",
    "findings",
    "protocol",
    "controls",
    "ceilings",
}
GROUP_KEYS = {"title", "configs", "eval", "metrics", "figure", "target"}
FINDING_KEYS = {"id", "claim", "comparisons", "summary"}
COMPARISON_KEYS = {"group", "a", "b", "metric", "expect", "eval", "margin"}
PROTOCOL_KEYS = {"group", "config", "metric", "min_gain_over_copy"}
CONTROL_KEYS = {"control", "group", "sense", "with", "without"}
# The input a control measures: the condition sense (the group's target's other sense) or action.
CONTROL_SENSES = ("vision", "tactile", "action")
CEILING_KEYS = {"samples", "keep", "seed", "workers"}
CEILINGS_FILE = "ceilings.json"
# The score the ceilings, the input gains and the controls are compared on.
CEILING_METRIC = "mae_moving"
PROTOCOLS = ("default", "occluded")
DONE = "suite-run.json"
# OUT/suite.json and OUT/report/ are updated under this lock, by one process at a time.
SHARED_LOCK = ".suite.lock"
# How often a process whose remaining runs are all held by other processes looks again.
POLL_SECONDS = 10.0


class SuiteError(VtjaxError, ValueError):
    """A suite file, option or output folder is invalid; the message says which and the fix."""


# --------------------------------------------------------------------------------------------
# Suite files


def _check_keys(where: str, value: dict, allowed: set[str], required: set[str]) -> None:
    if not isinstance(value, dict):
        raise SuiteError(f"{where}: expected a JSON object")
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise SuiteError(f"{where}: unknown keys {unknown}; valid: {sorted(allowed)}")
    missing = sorted(required - set(value))
    if missing:
        raise SuiteError(f"{where}: missing keys {missing}")


def suite_path(name: str | pathlib.Path) -> pathlib.Path:
    """A suite file: a path, or a name in configs/suites/ (with or without .json)."""
    path = pathlib.Path(name)
    candidates = [path, path.with_suffix(".json"), SUITES_DIR / path, SUITES_DIR / f"{path}.json"]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    raise SuiteError(f"suite {name!r} not found; the suites in {SUITES_DIR}: {list_suites()}")


def list_suites() -> list[str]:
    return sorted(p.stem for p in SUITES_DIR.glob("*.json"))


def _group_with(at: str, groups: dict, entry: dict, sides: tuple[str, ...]) -> dict:
    """The group `entry["group"]` names, checked to hold the configs `entry` names in `sides`."""
    group = groups.get(entry["group"])
    if group is None:
        raise SuiteError(f"{at}: unknown group {entry['group']!r}; valid: {list(groups)}")
    for side in sides:
        if entry[side] not in group["configs"]:
            raise SuiteError(
                f"{at}: {side}={entry[side]!r} is not a config of group "
                f"{entry['group']!r}: {group['configs']}"
            )
    return group


def validate(suite: dict, where: str) -> dict:
    """Checks a suite's structure and cross-references; returns it unchanged."""
    _check_keys(where, suite, SUITE_KEYS, {"scales", "groups", "seeds"})
    for scale, spec in suite["scales"].items():
        _check_keys(f"{where}: scales.{scale}", spec, {"configs", "set", "note"}, {"configs"})
    groups = suite["groups"]
    for name, group in groups.items():
        _check_keys(f"{where}: groups.{name}", group, GROUP_KEYS, {"title", "configs"})
        bad = [v for v in group.get("eval", ["default"]) if v not in PROTOCOLS]
        if bad:
            raise SuiteError(f"{where}: groups.{name}.eval {bad}: choose from {PROTOCOLS}")
    for i, finding in enumerate(suite.get("findings", [])):
        at = f"{where}: findings[{i}]"
        _check_keys(at, finding, FINDING_KEYS, {"id", "claim", "comparisons"})
        for j, comparison in enumerate(finding["comparisons"]):
            cat = f"{at}.comparisons[{j}]"
            _check_keys(cat, comparison, COMPARISON_KEYS, {"group", "a", "b", "metric", "expect"})
            group = _group_with(cat, groups, comparison, ("a", "b"))
            if comparison["expect"] not in stats.EXPECTATIONS:
                raise SuiteError(f"{cat}: expect must be one of {stats.EXPECTATIONS}")
            if comparison.get("eval", "default") not in group.get("eval", ["default"]):
                raise SuiteError(f"{cat}: eval {comparison['eval']!r} is not run by its group")
    if "protocol" in suite:
        _check_keys(f"{where}: protocol", suite["protocol"], PROTOCOL_KEYS, PROTOCOL_KEYS)
    names = [control.get("control") for control in suite.get("controls", [])]
    for i, control in enumerate(suite.get("controls", [])):
        at = f"{where}: controls[{i}]"
        _check_keys(at, control, CONTROL_KEYS, CONTROL_KEYS)
        if names.count(control["control"]) > 1:
            raise SuiteError(f"{at}: control {control['control']!r} is named twice")
        _group_with(at, groups, control, ("with", "without"))
        if control["sense"] not in CONTROL_SENSES:
            raise SuiteError(f"{at}: sense {control['sense']!r}: choose from {CONTROL_SENSES}")
    setting = suite.get("ceilings", {})
    if setting is not False:
        at = f"{where}: ceilings (an object, or false for none)"
        _check_keys(at, setting, CEILING_KEYS, set())
        bad = [k for k, v in setting.items() if not isinstance(v, int) or v < 0]
        if bad:
            raise SuiteError(f"{where}: ceilings.{bad[0]}: give a non-negative integer")
        samples = setting.get("samples", ceilings.DEFAULT_SAMPLES)
        if not 1 <= setting.get("keep", ceilings.DEFAULT_KEEP) <= samples:
            raise SuiteError(f"{where}: ceilings.keep must be in 1..samples ({samples})")
    return suite


def load_suite(name: str | pathlib.Path) -> tuple[dict, pathlib.Path]:
    path = suite_path(name)
    try:
        suite = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise SuiteError(f"{path}: invalid JSON at line {err.lineno}: {err.msg}") from None
    return validate(suite, str(path)), path


# --------------------------------------------------------------------------------------------
# The plan: which runs, with which configs


@dataclasses.dataclass(frozen=True)
class SuiteRun:
    """One (config, seed) of the suite and where it lives."""

    config_name: str
    seed: int
    workdir: pathlib.Path
    config: Config
    evals: tuple[str, ...]

    @property
    def name(self) -> str:
        return self.workdir.name

    @property
    def mark(self) -> pathlib.Path:
        return self.workdir / DONE


@dataclasses.dataclass(frozen=True)
class CeilingsJob:
    """The information ceilings of the `groups` whose first configs share what ceilings depend
    on (`_ceiling_inputs`), computed once under the lock of `workdir` (`OUT/ceilings/<first
    group>/`) from the first group's first config at the first seed; `configs` are all the
    groups' configs, which must share those inputs too."""

    groups: tuple[str, ...]
    workdir: pathlib.Path
    config_name: str
    configs: tuple[Config, ...]
    settings: dict  # the suite's "ceilings" object: samples, keep, seed, workers

    @property
    def group(self) -> str:
        return self.groups[0]

    @property
    def name(self) -> str:
        return f"ceilings-{self.group}"

    @property
    def mark(self) -> pathlib.Path:
        return self.workdir / CEILINGS_FILE


def selected_groups(suite: dict, only: list[str] | None) -> list[str]:
    groups = list(suite["groups"])
    if not only:
        return groups
    unknown = [g for g in only if g not in groups]
    if unknown:
        raise SuiteError(f"--only {unknown}: the suite's groups are {groups}")
    return [g for g in groups if g in only]


def plan(settings: dict, out: pathlib.Path) -> list[SuiteRun]:
    """The runs of the recorded `settings` (see `settings_for`), in suite order.

    Configs that resolve to the same settings (Table 2's 4 context frames is Table 1's proposed
    fusion) share one run, named after the first of them in the whole suite: it is trained once,
    scored with every protocol any group asks of it, and reported under each name. Names,
    protocols and sharing are worked out over all groups, so `--only` picks runs without
    changing them."""
    suite, scale = settings["suite"], settings["scale"]
    spec = suite["scales"][scale]
    config_dir = pathlib.Path(settings["suite_dir"]) / spec["configs"]
    overrides = list(spec.get("set", [])) + list(settings["set"])
    evals: dict[str, list[str]] = {}
    for group in suite["groups"].values():
        for name in group["configs"]:
            for protocol in group.get("eval", ["default"]):
                if protocol not in evals.setdefault(name, []):
                    evals[name].append(protocol)
    selected = {
        name
        for group in selected_groups(suite, settings["only"])
        for name in suite["groups"][group]["configs"]
    }
    runs = []  # seed-major: a suite cut short still has every config at its first seeds
    for seed in settings["seeds"]:
        workdirs: dict[str, pathlib.Path] = {}
        shared: dict[pathlib.Path, list[str]] = {}
        seed_runs = []
        for name, protocols in evals.items():
            try:
                config = config_lib.load(config_dir / name, [*overrides, f"train.seed={seed}"])
            except config_lib.ConfigError as err:
                raise SuiteError(f"config {name} at scale {scale}: {err}") from None
            identity = json.dumps({**config_lib.to_dict(config), "name": ""}, sort_keys=True)
            workdir = workdirs.setdefault(identity, out / "runs" / f"{name}-seed{seed}")
            union = shared.setdefault(workdir, [])
            union += [v for v in protocols if v not in union]
            seed_runs.append(SuiteRun(name, seed, workdir, config, ()))
        runs += [
            dataclasses.replace(run, evals=tuple(shared[run.workdir]))
            for run in seed_runs
            if run.config_name in selected
        ]
    return runs


def distinct(runs: list[SuiteRun]) -> list[SuiteRun]:
    """The runs to train: one per run directory, the first name that asks for it."""
    first: dict[pathlib.Path, SuiteRun] = {}
    for run in runs:
        first.setdefault(run.workdir, run)
    return list(first.values())


def settings_for(suite_name, *, scale, seeds, only, overrides) -> dict:
    suite, path = load_suite(suite_name)
    if scale not in suite["scales"]:
        raise SuiteError(f"--scale {scale!r}: the suite's scales are {list(suite['scales'])}")
    selected_groups(suite, only)
    return {
        "suite_file": str(path),
        "suite_dir": str(path.parent),
        "suite": suite,
        "scale": scale,
        "seeds": list(seeds if seeds else suite["seeds"]),
        "only": list(only or []),
        "set": list(overrides),
    }


def _without_prose(suite: dict) -> dict:
    """A suite without the texts that only explain it (its description, the scales' notes, the
    groups' titles, the findings' claims and summaries): what its runs and verdicts depend on.
    Texts are dropped only where they sit, so a group or scale may be called anything."""

    def drop(entry: dict, keys: set[str]) -> dict:
        return {k: v for k, v in entry.items() if k not in keys}

    return {
        **drop(suite, {"description"}),
        "scales": {name: drop(spec, {"note"}) for name, spec in suite["scales"].items()},
        "groups": {name: drop(group, {"title"}) for name, group in suite["groups"].items()},
        "findings": [drop(f, {"claim", "summary"}) for f in suite.get("findings", [])],
    }


def record_settings(out: pathlib.Path, settings: dict) -> dict:
    """Writes OUT/suite.json, or checks that a rerun asks for the same suite, scale and
    overrides. Seeds and groups may grow: the recorded ones become the union (no --only = all).
    A suite whose texts alone changed is the same suite; the new texts are recorded. The check
    and the write hold OUT's shared lock, so processes starting together on one folder agree."""
    run_lib.writable(out, "--out")
    with lock.exclusive(out / SHARED_LOCK):
        return _record_settings(out, settings)


def _record_settings(out: pathlib.Path, settings: dict) -> dict:
    path = out / "suite.json"
    if path.exists():
        saved = json.loads(path.read_text())
        same = {
            "suite": _without_prose(saved["suite"]) == _without_prose(settings["suite"]),
            "scale": saved["scale"] == settings["scale"],
            "set": saved["set"] == settings["set"],
        }
        for key, equal in same.items():
            if not equal:
                raise SuiteError(
                    f"{out} holds a suite run with another {key} ({path}); use another --out, "
                    "or rerun with the recorded settings"
                )
        seeds = saved["seeds"] + [s for s in settings["seeds"] if s not in saved["seeds"]]
        if saved["only"] and settings["only"]:
            only = saved["only"] + [g for g in settings["only"] if g not in saved["only"]]
        else:
            only = []
        settings = {**saved, "suite": settings["suite"], "seeds": seeds, "only": only}
    run_lib.write_atomically(path, json.dumps(settings, indent=1))
    return settings


# --------------------------------------------------------------------------------------------
# Running


def eval_dir(run: SuiteRun, protocol: str) -> pathlib.Path:
    occlude = True if protocol == "occluded" else run.config.data.occlude
    return evaluation.output_dir(run.workdir, run.config, run.config.eval.split, occlude)


def finished(run: SuiteRun | CeilingsJob) -> bool:
    return run.mark.is_file()


def ceiling_jobs(settings: dict, out: pathlib.Path, runs: list[SuiteRun]) -> list[CeilingsJob]:
    """The CeilingsJobs of the selected groups, one per distinct `_ceiling_inputs` of their
    first configs (Tables 1 and 2 share their data: one computation); none when the suite turns
    ceilings off. `runs` is the plan (`plan`) of the recorded settings."""
    suite = settings["suite"]
    if suite.get("ceilings", {}) is False:
        return []
    first = {}
    for run in runs:
        first.setdefault(run.config_name, run)
    jobs: dict[str, CeilingsJob] = {}
    for group in selected_groups(suite, settings["only"]):
        names = [n for n in suite["groups"][group]["configs"] if n in first]
        if not names:
            continue
        configs = tuple(first[n].config for n in names)
        key = json.dumps(_ceiling_inputs(configs[0]), sort_keys=True)
        if key in jobs:
            job = jobs[key]
            jobs[key] = dataclasses.replace(
                job, groups=(*job.groups, group), configs=(*job.configs, *configs)
            )
        else:
            folder = out / "ceilings" / group
            jobs[key] = CeilingsJob((group,), folder, names[0], configs, suite.get("ceilings", {}))
    return list(jobs.values())


def _ceiling_inputs(config: Config) -> dict:
    """What a group's ceilings depend on: its data, evaluation and target."""
    fields = config_lib.to_dict(config)
    return {"data": fields["data"], "eval": fields["eval"], "target": config.model.target}


def _generated(config: Config) -> bool:
    """Whether the config's dataset comes from the built-in generator (its dataset.json names
    one); anything else is recorded data."""
    path = run_lib.dataset_root(config) / "dataset.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("generator"), dict)


def execute_ceilings(job: CeilingsJob) -> dict:
    """Computes one group's ceilings and writes `job.mark`: `{"group", "config", "status",
    "seconds", "report"}` with status "computed" (report: the `vtjax.ceilings` report), or
    "recorded" / "unavailable" with the `reason` instead of a report. The caller holds the
    job's lock."""
    start = time.perf_counter()
    config = job.configs[0]
    entry = {"groups": list(job.groups), "config": job.config_name, "split": config.eval.split}
    differ = any(_ceiling_inputs(other) != _ceiling_inputs(config) for other in job.configs)
    try:
        if differ:
            raise ceilings.CeilingError(
                f"the configs of group {job.group!r} differ in their data, evaluation or target, "
                "so no one ceiling serves them all"
            )
        s = job.settings
        report = ceilings.ceilings(
            config,
            split=config.eval.split,
            samples=s.get("samples", ceilings.DEFAULT_SAMPLES),
            keep=s.get("keep", ceilings.DEFAULT_KEEP),
            seed=s.get("seed", ceilings.DEFAULT_SEED),
            workers=s.get("workers", 1),
        )
        entry.update(status="computed", report=report)
    except data_lib.DataError as err:
        entry.update(status="unavailable" if _generated(config) else "recorded", reason=str(err))
    entry["seconds"] = round(time.perf_counter() - start, 1)
    job.workdir.mkdir(parents=True, exist_ok=True)
    run_lib.write_atomically(job.mark, json.dumps(entry, indent=1))
    return entry


def execute(run: SuiteRun) -> dict:
    """Trains (or resumes), evaluates and scores one run, then marks it finished (DONE: its
    timings and the pid and host that finished it); returns the mark. The caller holds the
    run's lock: another process could otherwise take the run between training and the mark."""
    start = time.perf_counter()
    result = training.train(run.config, run.workdir)
    if getattr(result, "status", "") == "interrupted":
        raise KeyboardInterrupt
    trained = time.perf_counter()
    for protocol in PROTOCOLS:
        evaluators = []
        if protocol == "default" and not (run.workdir / "eval" / "metrics.json").is_file():
            evaluators.append(evaluation.Scores)
        if protocol in run.evals:
            evaluators.append(attribution.Attribution)
        if evaluators:
            occlude = True if protocol == "occluded" else None
            evaluation.evaluate(
                run.workdir, evaluators, occlude=occlude, out=eval_dir(run, protocol)
            )
    done = time.perf_counter()
    mark = {
        "config": run.config_name,
        "seed": run.seed,
        "train_s": round(trained - start, 1),
        "eval_s": round(done - trained, 1),
        "pid": os.getpid(),
        "host": socket.gethostname(),
    }
    run_lib.write_atomically(run.workdir / DONE, json.dumps(mark))
    return mark


def work_through(runs: list[SuiteRun] | list[CeilingsJob], *, wait: bool = True) -> dict[str, dict]:
    """Executes every unfinished run (or CeilingsJob) that no other process holds, in suite
    order, pass after pass, until every run is finished or, without `wait`, until the others
    hold all the rest; returns what the others hold (`{run name: its lock file's JSON}`, empty
    when all finished).

    A run is executed under its run directory's lock (`vtjax.lock`), so processes on one
    output folder split the runs between them: a run that another process holds is skipped with
    one line and tried again after the pass, and once only held runs are left, every
    POLL_SECONDS (a holder that stops before finishing leaves its run to be taken over). The
    ETA is the time the unfinished runs take at the pace runs have finished since this process
    started, its own and the other processes' together."""
    start, finished_before = time.perf_counter(), sum(map(finished, runs))
    announced: dict[str, dict] = {}
    waiting_for: set[str] = set()
    while True:
        held, worked = {}, False
        for run in runs:
            if finished(run):
                continue
            guard = lock.WorkdirLock(run.workdir)
            try:
                guard.acquire()
            except lock.LockHeld as err:
                held[run.name] = err.holder
                if announced.get(run.name) != err.holder:
                    print(f"skip {run.name}: held by {lock.describe(err.holder)}", flush=True)
                    announced[run.name] = err.holder
                continue
            with guard:
                if finished(run):  # by another process since the check above
                    continue
                worked = True
                count = sum(map(finished, runs))
                print(f"{run.name}: starting ({count} of {len(runs)} finished)", flush=True)
                if isinstance(run, CeilingsJob):
                    mark = execute_ceilings(run)
                    what = f"{mark['status']} in {mark['seconds']:.0f} s"
                else:
                    mark = execute(run)
                    what = f"train {mark['train_s']:.0f} s, evaluation {mark['eval_s']:.0f} s"
            count = sum(map(finished, runs))
            elapsed = time.perf_counter() - start
            eta = elapsed / (count - finished_before) * (len(runs) - count)
            print(
                f"{run.name} done: {what}; {count} of {len(runs)} finished; elapsed "
                f"{clock(elapsed, hours_always=True)}, eta {clock(eta, hours_always=True)}",
                flush=True,
            )
        if not held or not wait:
            return held
        if not worked:
            if set(held) != waiting_for:
                waiting_for = set(held)
                print(
                    f"waiting for the other processes to finish {', '.join(held)}; looking "
                    f"again every {POLL_SECONDS:.0f} s",
                    flush=True,
                )
            time.sleep(POLL_SECONDS)


def run_suite(
    suite_name,
    out,
    *,
    scale="cpu",
    seeds=None,
    only=None,
    overrides=(),
    wait=True,
    with_ceilings=True,
) -> dict:
    """Executes the suite's unfinished runs beside any other process on `out`
    (`work_through`), then, once all are finished, the groups' missing ceilings (unless
    `with_ceilings` is false), then writes the report; returns the report."""
    out = pathlib.Path(out)
    requested = settings_for(suite_name, scale=scale, seeds=seeds, only=only, overrides=overrides)
    settings = record_settings(out, requested)
    planned = plan({**settings, "seeds": requested["seeds"], "only": requested["only"]}, out)
    check_controls(settings["suite"], planned)
    runs = distinct(planned)
    todo = [run for run in runs if not finished(run)]
    print(
        f"suite: {len(runs)} runs, {len(runs) - len(todo)} finished, {len(todo)} to do", flush=True
    )
    held = work_through(runs, wait=wait)
    if not held and with_ceilings:
        held = work_through(
            ceiling_jobs({**settings, "only": requested["only"]}, out, planned), wait=wait
        )
    report = write_report(out)
    if held:
        print(
            "left to the processes that hold them: "
            + "; ".join(f"{name} ({lock.describe(holder)})" for name, holder in held.items())
            + ". The process that finishes the last run writes the whole report; "
            f"python -m vtjax.suite report {out} rebuilds it at any time",
            flush=True,
        )
    return report


# --------------------------------------------------------------------------------------------
# Collecting per-trial scores


def read_scores(run: SuiteRun, protocol: str) -> dict | None:
    path = eval_dir(run, protocol) / "attribution.json"
    if not finished(run) or not path.is_file():
        return None
    return json.loads(path.read_text())


def cells(reports: list[dict], method: str, metric: str) -> tuple[np.ndarray, list[str]] | None:
    """`[S, N]` per-trial scores of `method` over the seeds' reports, keeping the trials that
    have a value in every seed; None when there is none."""
    if not reports or any(metric not in r["variants"].get(method, {}) for r in reports):
        return None
    trials = reports[0]["trials"]
    values = np.array(
        [
            [np.nan if v is None else v for v in r["variants"][method][metric]["per_trial"]]
            for r in reports
        ]
    )
    keep = ~np.isnan(values).any(axis=0)
    if not keep.any():
        return None
    return values[:, keep], [t for t, k in zip(trials, keep, strict=True) if k]


def aligned(a, b):
    """The two `cells` results restricted to their common trials (the pairing)."""
    (va, ta), (vb, tb) = a, b
    common = [t for t in ta if t in tb]
    if not common:
        return None
    return va[:, [ta.index(t) for t in common]], vb[:, [tb.index(t) for t in common]]


def per_step_cells(reports: list[dict], method: str, metric: str, step: int) -> np.ndarray | None:
    values = np.array(
        [
            [
                np.nan if row[step] is None else row[step]
                for row in r["variants"][method][metric]["per_trial_step"]
            ]
            for r in reports
        ]
    )
    values = values[:, ~np.isnan(values).any(axis=0)]
    return values if values.size else None


# --------------------------------------------------------------------------------------------
# The report


def collect(out: pathlib.Path) -> tuple[dict, list[SuiteRun], dict]:
    settings = json.loads(_settings_file(out).read_text())
    runs = plan(settings, out)
    scores: dict = {}
    for run in runs:
        for protocol in run.evals:
            report = read_scores(run, protocol)
            if report is not None:
                scores.setdefault((run.config_name, protocol), []).append(report)
    return settings, runs, scores


def interval_cell(value: dict | None, digits: int = 4) -> str:
    if value is None:
        return "—"
    return f"{value['mean']:.{digits}f} [{value['low']:.{digits}f}, {value['high']:.{digits}f}]"


def group_table(suite: dict, group: str, scores: dict) -> dict:
    spec = suite["groups"][group]
    metrics_ = spec.get("metrics", ["mae", "ssim", "mae_moving"])
    out = {"title": spec["title"], "metrics": metrics_, "evals": {}}
    for protocol in spec.get("eval", ["default"]):
        rows = []
        baselines = {}
        for name in spec["configs"]:
            reports = scores.get((name, protocol), [])
            row = {"config": name, "seeds": len(reports), "values": {}, "attribution": {}}
            for metric in metrics_:
                got = cells(reports, "model", metric)
                row["values"][metric] = stats.interval(got[0]).as_dict() if got else None
                copy = cells(reports, "copy_last_frame", metric)
                if copy and metric not in baselines:
                    baselines[metric] = stats.interval(copy[0]).as_dict()
            if reports:
                row["trials"] = len(reports[0]["trials"])
                for method in ablations.ABLATED:
                    pair = [cells(reports, m, "mae_moving") for m in ("model", method)]
                    if all(pair):
                        model_cells, method_cells = aligned(*pair)
                        gap = stats.improvement(model_cells, method_cells, same_runs=True)
                        row["attribution"][method] = gap.as_dict()
            rows.append(row)
        out["evals"][protocol] = {"rows": rows, "copy_last_frame": baselines}
    return out


def one_input_apart(a: Config, b: Config) -> tuple[str, Config, Config] | None:
    """(input, config with it, config without it) when `a` and `b` differ by one input alone:
    "condition" (one has a condition sense, the other `model.condition="none"`) or "action"
    (`model.use_action`); None otherwise."""
    da = {**config_lib.to_dict(a), "name": ""}
    db = {**config_lib.to_dict(b), "name": ""}
    ma, mb = da.pop("model"), db.pop("model")
    if da != db:
        return None
    differ = {key for key in ma if ma[key] != mb[key]}
    if differ == {"condition"} and "none" in (a.model.condition, b.model.condition):
        return ("condition", b, a) if a.model.condition == "none" else ("condition", a, b)
    if differ == {"use_action"}:
        return ("action", a, b) if a.model.use_action else ("action", b, a)
    return None


def check_controls(suite: dict, runs: list[SuiteRun]) -> None:
    """Each control's `with` and `without` differ by its sense alone (`one_input_apart`): the
    condition sense named by `sense`, or action."""
    configs = {run.config_name: run.config for run in runs}
    for control in suite.get("controls", []):
        if control["with"] not in configs or control["without"] not in configs:
            continue  # its group is not selected
        apart = one_input_apart(configs[control["with"]], configs[control["without"]])
        ok = apart is not None and apart[1].name == configs[control["with"]].name
        if ok and control["sense"] != "action":
            ok = apart[0] == "condition" and apart[1].model.condition == control["sense"]
        elif ok:
            ok = apart[0] == "action"
        if not ok:
            raise SuiteError(
                f"controls {control['control']!r}: {control['with']} and {control['without']} "
                f"must differ by {control['sense']} alone ({control['with']} using it). Fix: "
                "name a pair of configs of the group that differ only in model.condition "
                "(or model.use_action for sense action)"
            )


def read_ceilings(jobs: list[CeilingsJob], group: str) -> dict | None:
    """The cached ceilings of a group (`execute_ceilings`), None before they are computed: the
    first of the folders of its job's groups that holds them (which group of a job comes first
    depends on `--only`)."""
    for job in jobs:
        if group in job.groups:
            for name in job.groups:
                path = job.workdir.parent / name / CEILINGS_FILE
                if path.is_file():
                    return json.loads(path.read_text())
    return None


def _per_trial(report: dict, oracle: str) -> np.ndarray:
    values = report["variants"][oracle][CEILING_METRIC]["per_trial"]
    values = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    return values[~np.isnan(values)][None, :]


def input_gain(
    report: dict | None, scores: dict, input_: str, with_: Config, without: Config
) -> dict:
    """What one input is worth on CEILING_METRIC: the oracle gap (the perfect model's gain,
    with its interval; None without ceilings), the trained gap (`without`'s error minus
    `with_`'s, paired over test trials, seeds crossed; None while runs are missing) and the
    share of the oracle gap the trained models recover (`ceilings.recovered_share`)."""
    out = {"input": input_, "with": with_.name, "without": without.name, "oracle_gap": None}
    if report is not None:
        used = with_.model.condition != "none"
        rows = ceilings.ceiling_rows(report, used, with_.model.use_action)
        out["oracle_gap"] = rows[f"{input_}_gap"].get(CEILING_METRIC)
    a = cells(scores.get((with_.name, "default"), []), "model", CEILING_METRIC)
    b = cells(scores.get((without.name, "default"), []), "model", CEILING_METRIC)
    pair = aligned(a, b) if a and b else None
    out["model_gap"] = None if pair is None else stats.improvement(*pair).as_dict()
    out["recovered"] = None
    if out["oracle_gap"] is not None and pair is not None:
        out["recovered"] = ceilings.recovered_share(
            out["oracle_gap"]["mean"], float(pair[1].mean()), float(pair[0].mean())
        )
    return out


def ceiling_table(jobs: list[CeilingsJob], suite: dict, group: str, configs: dict, scores):
    """A group's reference rows: the four oracles on CEILING_METRIC (mean [interval] over test
    trials) and, per pair of its configs one input apart, that input's `input_gain`; or the
    status (and reason) of ceilings that are off, not computed yet, or impossible."""
    if suite.get("ceilings", {}) is False:
        return {"status": "off"}
    entry = read_ceilings(jobs, group)
    if entry is None:
        return {"status": "not computed"}
    if entry["status"] != "computed":
        return {"status": entry["status"], "reason": entry["reason"]}
    report = entry["report"]
    names = [n for n in suite["groups"][group]["configs"] if n in configs]
    pairs = []
    for a, b in itertools.combinations(names, 2):
        apart = one_input_apart(configs[a], configs[b])
        if apart is not None:
            pairs.append(input_gain(report, scores, *apart))
    return {
        "status": "computed",
        "split": entry["split"],
        "samples": report["samples"],
        "keep": report["keep"],
        "condition": report["condition"],
        "oracles": {
            oracle: stats.interval(_per_trial(report, oracle)).as_dict()
            for oracle in ceilings.ORACLES
        },
        "pairs": pairs,
    }


def controls_result(jobs: list[CeilingsJob], suite: dict, groups: list[str], configs, scores):
    """`controls.json`: per control of a selected group `{"control", "sense", "ceiling_gap",
    "model_gap": {"mean", "low", "high"}, "recovered"}` (docs/experiments.md)."""
    results = []
    for control in suite.get("controls", []):
        if control["group"] not in groups:
            continue
        entry = read_ceilings(jobs, control["group"])
        report = entry["report"] if entry and entry["status"] == "computed" else None
        input_ = "action" if control["sense"] == "action" else "condition"
        gain = input_gain(
            report, scores, input_, configs[control["with"]], configs[control["without"]]
        )
        model_gap = gain["model_gap"]
        results.append(
            {
                "control": control["control"],
                "sense": control["sense"],
                "ceiling_gap": gain["oracle_gap"]["mean"] if gain["oracle_gap"] else None,
                "model_gap": None
                if model_gap is None
                else {k: model_gap[k] for k in ("mean", "low", "high")},
                "recovered": gain["recovered"],
            }
        )
    return results


def comparison_result(comparison: dict, scores: dict) -> dict:
    protocol = comparison.get("eval", "default")
    metric = comparison["metric"]
    a = cells(scores.get((comparison["a"], protocol), []), "model", metric)
    b = cells(scores.get((comparison["b"], protocol), []), "model", metric)
    result = {**comparison, "eval": protocol}
    if not a or not b or aligned(a, b) is None:
        return {**result, "verdict": "missing", "improvement": None}
    va, vb = aligned(a, b)
    higher = metric_registry.higher_is_better(metric)
    gain = stats.improvement(va, vb, higher_is_better=higher)
    margin = comparison.get("margin", stats.MARGIN) * abs(float(vb.mean()))
    verdict = stats.verdict(comparison["expect"], gain.low, gain.high, margin, gain.seeds)
    return {
        **result,
        "improvement": gain.as_dict(),
        "relative": gain.mean / float(vb.mean()),
        "margin": margin,
        "verdict": verdict,
    }


def protocol_checks(suite: dict, scores: dict) -> dict | None:
    spec = suite.get("protocol")
    if not spec:
        return None
    reports = scores.get((spec["config"], "default"), [])
    model_cells = cells(reports, "model", spec["metric"])
    out = {**spec, "seeds": len(reports)}
    if not model_cells:
        return {**out, "status": "missing"}
    for baseline in ("copy_last_frame", "shuffled_action"):
        other = cells(reports, baseline, spec["metric"])
        if other:
            va, vb = aligned(model_cells, other)
            out[baseline] = {
                "relative": stats.improvement(va, vb, relative=True, same_runs=True).as_dict(),
                "absolute": stats.improvement(va, vb, same_runs=True).as_dict(),
            }
    copy = out.get("copy_last_frame", {}).get("relative")
    shuffled = out.get("shuffled_action", {}).get("absolute")
    out["status"] = (
        "met"
        if copy and shuffled and copy["mean"] >= spec["min_gain_over_copy"] and shuffled["low"] > 0
        else "not met"
    )
    return out


def _settings_file(out: pathlib.Path) -> pathlib.Path:
    path = out / "suite.json"
    if not path.is_file():
        raise SuiteError(f"{out} holds no suite run (no suite.json): run python -m vtjax.suite run")
    return path


def write_report(out: pathlib.Path) -> dict:
    """Rebuilds OUT/report/ (tables.md, tables.json, findings.md, figures) from finished runs,
    holding OUT's shared lock from reading the runs to the last file: of processes that report
    on one folder at once, the later one reads every run the earlier one read, and its report
    replaces the other's whole."""
    out = pathlib.Path(out)
    _settings_file(out)
    with lock.exclusive(out / SHARED_LOCK):
        return _write_report(out)


def _write_report(out: pathlib.Path) -> dict:
    settings, planned, scores = collect(out)
    runs = distinct(planned)
    suite = settings["suite"]
    groups = selected_groups(suite, settings["only"])
    missing = [run.name for run in runs if not finished(run)]
    configs = {}
    for run in planned:
        configs.setdefault(run.config_name, run.config)
    jobs = ceiling_jobs(settings, out, planned)
    tables = {
        group: {
            **group_table(suite, group, scores),
            "ceilings": ceiling_table(jobs, suite, group, configs, scores),
        }
        for group in groups
    }
    findings = []
    for finding in suite.get("findings", []):
        if not all(c["group"] in groups for c in finding["comparisons"]):
            continue
        results = [comparison_result(c, scores) for c in finding["comparisons"]]
        verdicts = [r["verdict"] for r in results]
        verdict = "missing" if "missing" in verdicts else stats.combine(verdicts)
        findings.append({**finding, "comparisons": results, "verdict": verdict})
    report = {
        "scale": settings["scale"],
        "seeds": settings["seeds"],
        "set": settings["set"],
        "runs": len(runs),
        "missing": missing,
        "method": stats.METHOD.format(resamples=stats.RESAMPLES, seed=stats.RESAMPLE_SEED),
        "tables": tables,
        "findings": findings,
        "protocol": protocol_checks(suite, scores)
        if "protocol" in suite and (suite["protocol"]["group"] in groups)
        else None,
    }
    folder = out / "report"
    folder.mkdir(parents=True, exist_ok=True)
    run_lib.write_atomically(folder / "tables.json", json.dumps(report, indent=1))
    run_lib.write_atomically(folder / "tables.md", tables_markdown(report))
    run_lib.write_atomically(folder / "findings.md", findings_markdown(report))
    controls = controls_result(jobs, suite, groups, configs, scores)
    run_lib.write_atomically(folder / "controls.json", json.dumps(controls, indent=1))
    for group in groups:
        if suite["groups"][group].get("figure"):
            plot_group(folder / f"{suite['groups'][group]['figure']}.png", suite, group, scores)
    timings = {
        run.name: json.loads((run.workdir / DONE).read_text()) for run in runs if finished(run)
    }
    run_lib.write_atomically(folder / "timing.json", json.dumps(timings, indent=1))
    print(f"wrote {folder}/ ({len(runs) - len(missing)} of {len(runs)} runs finished)")
    return report


def tables_markdown(report: dict) -> str:
    lines = [
        f"# Tables (scale {report['scale']}, seeds {report['seeds']})",
        "",
        "Each cell: mean over seeds and test trials [95 % interval]. Method: "
        + report["method"]
        + ".",
        "",
    ]
    if report["missing"]:
        lines += [f"Missing runs ({len(report['missing'])}): {', '.join(report['missing'])}", ""]
    for table in report["tables"].values():
        for protocol, body in table["evals"].items():
            title = table["title"] + ("" if protocol == "default" else f" ({protocol})")
            names = [metric_registry.title(m) for m in table["metrics"]]
            lines += [f"## {title}", "", "| config | seeds | " + " | ".join(names) + " |"]
            lines.append("| --- | --- |" + " --- |" * len(names))
            for row in body["rows"]:
                values = [interval_cell(row["values"].get(m)) for m in table["metrics"]]
                lines.append(f"| {row['config']} | {row['seeds']} | " + " | ".join(values) + " |")
            copy = [interval_cell(body["copy_last_frame"].get(m)) for m in table["metrics"]]
            lines += ["| copy last frame | | " + " | ".join(copy) + " |", ""]
            attributed = [r for r in body["rows"] if r["attribution"]]
            if attributed:
                methods = [m for m in ablations.ABLATED if m != "copy_last_frame"]
                lines += [
                    "Attribution: moving-region MAE of the ablated input minus the intact model "
                    "(positive: the model uses that input).",
                    "",
                    "| config | " + " | ".join(methods) + " |",
                    "| --- |" + " --- |" * len(methods),
                ]
                for row in attributed:
                    got = [interval_cell(row["attribution"].get(m), 5) for m in methods]
                    lines.append(f"| {row['config']} | " + " | ".join(got) + " |")
                lines.append("")
        lines += ceilings_markdown(table["ceilings"])
    return "\n".join(lines)


# How tables.md names each oracle of `vtjax.ceilings` and the state of a group's ceilings.
ORACLE_NAMES = {
    "full": "full information",
    "no_condition": "without the condition ({condition})",
    "no_action": "without action",
    "none": "without both",
}
CEILING_STATUS = {
    "off": "Information ceilings: off (the suite's `ceilings` is false).",
    "not computed": "Information ceilings: not computed yet (`python -m vtjax.suite run` "
    "computes them once every run is finished).",
    "recorded": "Information ceilings: recorded data: no ceilings ({reason}).",
    "unavailable": "Information ceilings: none ({reason}).",
}


def ceilings_markdown(table: dict) -> list[str]:
    """A group's ceiling reference rows and input gains (`ceiling_table`), or its status line."""
    if table["status"] != "computed":
        return [CEILING_STATUS[table["status"]].format(reason=table.get("reason", "")), ""]
    lines = [
        "Information ceilings: what a perfect model reaches with and without each input, "
        f"moving-region MAE on the {table['split']} split, mean [95 % interval] over trials "
        f"({table['samples']} prior draws, {table['keep']} kept per window).",
        "",
        "| oracle | moving-region MAE |",
        "| --- | --- |",
    ]
    for oracle, value in table["oracles"].items():
        name = ORACLE_NAMES[oracle].format(condition=table["condition"])
        lines.append(f"| {name} | {interval_cell(value, 5)} |")
    lines.append("")
    if table["pairs"]:
        lines += [
            "Gain from one input (error without it minus with it, moving-region MAE): the "
            "oracle's, the trained models' (paired over test trials, seeds crossed) and the "
            "share of the oracle's gain the trained models recover.",
            "",
            "| input | with | without | oracle gain | trained gain | recovered |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for pair in table["pairs"]:
            recovered = "—" if pair["recovered"] is None else f"{pair['recovered']:.0%}"
            input_ = table["condition"] if pair["input"] == "condition" else "action"
            lines.append(
                f"| {input_} | {pair['with']} | {pair['without']} | "
                f"{interval_cell(pair['oracle_gap'], 5)} | {interval_cell(pair['model_gap'], 5)}"
                f" | {recovered} |"
            )
        lines.append("")
    return lines


# How findings.md words each expectation of a comparison (config A ... config B).
RELATION = {
    "better": "better than",
    "at_least_as_good": "at least as good as",
    "no_better": "no better than",
}


def findings_markdown(report: dict) -> str:
    lines = [f"# Findings (scale {report['scale']}, seeds {report['seeds']})", ""]
    lines += [
        "Each comparison is the improvement of A over B on the same test trials (positive: A "
        "better), mean [95 % interval]. Method: " + report["method"] + ". Verdicts: `better` is "
        "reproduced when the interval lies above 0 and contradicted when below; "
        "`at_least_as_good` is reproduced when the interval lies above -margin and contradicted "
        "when below it; `no_better` is reproduced when it lies below +margin and contradicted "
        "when above it; margin = 5 % of B's mean; a comparison with fewer than "
        f"{stats.MIN_SEEDS} seeds per config is inconclusive whatever its interval. A finding "
        "is reproduced when all its comparisons are, contradicted when any is.",
        "",
    ]
    protocol = report.get("protocol")
    if protocol:
        lines += [f"## Protocol check: {protocol['config']} on {protocol['metric']}", ""]
        if protocol["status"] == "missing":
            lines += ["Missing: no finished run of the proposed model.", ""]
        else:
            for baseline in ("copy_last_frame", "shuffled_action"):
                got = protocol.get(baseline)
                if got:
                    lines.append(
                        f"- over {baseline}: relative gain {interval_cell(got['relative'], 3)}, "
                        f"absolute {interval_cell(got['absolute'], 5)}"
                    )
            lines += [
                f"- requirement: gain over copy-last-frame >= {protocol['min_gain_over_copy']:.0%}"
                f" and gain over shuffled-action above 0: **{protocol['status']}**",
                "",
            ]
    for finding in report["findings"]:
        lines += [f"## ({finding['id']}) {finding['claim']}: **{finding['verdict']}**", ""]
        for c in finding["comparisons"]:
            where = "" if c["eval"] == "default" else f", {c['eval']}"
            head = f"- {c['a']} {RELATION[c['expect']]} {c['b']} on {c['metric']}{where}"
            if c["improvement"] is None:
                lines.append(f"{head}: missing runs")
                continue
            lines.append(
                f"{head}: {interval_cell(c['improvement'], 5)} ({c['relative']:+.1%} of B), "
                f"margin {c['margin']:.5f}, seeds {c['improvement']['seeds']}, trials "
                f"{c['improvement']['trials']}: {c['verdict']}"
            )
        lines += ["", sentence(finding), ""]
    if report["missing"]:
        lines += [f"Missing runs: {', '.join(report['missing'])}", ""]
    return "\n".join(lines)


def sentence(finding: dict) -> str:
    """One sentence of reasoning for a finding's verdict."""
    verdict = finding["verdict"]
    parts = [c for c in finding["comparisons"] if c["improvement"] is not None]
    if verdict == "missing" or not parts:
        return "Not judged: some of its runs are not finished."
    if verdict == "reproduced":
        return "Every comparison's interval lies on the side the paper's claim predicts."
    if verdict == "contradicted":
        bad = [c for c in parts if c["verdict"] == "contradicted"]
        return (
            "The interval of "
            + ", ".join(f"{c['a']} vs {c['b']}" for c in bad)
            + " lies on the opposite side of the claim."
        )
    unsure = [c for c in parts if c["verdict"] == "inconclusive"]
    few = [c for c in unsure if c["improvement"]["seeds"] < stats.MIN_SEEDS]
    if few:
        return (
            f"Fewer than {stats.MIN_SEEDS} seeds per config for "
            + ", ".join(f"{c['a']} vs {c['b']}" for c in few)
            + ": an interval from one training per config leaves out the variation between"
            " trainings, so it cannot be judged yet."
        )
    return (
        "The interval of "
        + ", ".join(f"{c['a']} vs {c['b']}" for c in unsure)
        + " straddles the decision bound: these seeds and trials cannot tell."
    )


def plot_group(path: pathlib.Path, suite: dict, group: str, scores: dict) -> None:
    """Per-step mean and 95 % band of each config (and copy-last-frame) for MAE and the
    moving-region MAE (and MAE inside the box when the table has it); no figure while none of
    the group's runs is finished."""
    spec = suite["groups"][group]
    protocol = spec.get("eval", ["default"])[-1]
    if not any(scores.get((name, protocol)) for name in spec["configs"]):
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        m
        for m in ("mae", "mae_moving", "mae_inside", "ssim")
        if m in spec.get("metrics", ["mae", "ssim", "mae_moving"])
    ]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    for ax, metric in zip(axes[0], panels, strict=True):
        curves = [(name, "model") for name in spec["configs"]] + [
            (spec["configs"][0], "copy_last_frame")
        ]
        for name, method in curves:
            reports = scores.get((name, protocol), [])
            if not reports or metric not in reports[0]["variants"].get(method, {}):
                continue
            steps = reports[0]["steps"]
            means, lows, highs, xs = [], [], [], []
            for step in range(steps):
                values = per_step_cells(reports, method, metric, step)
                if values is None:
                    continue
                got = stats.interval(values, resamples=1000)
                xs.append(step + 1)
                means.append(got.mean)
                lows.append(got.low)
                highs.append(got.high)
            label = "copy last frame" if method == "copy_last_frame" else name
            style = "--" if method == "copy_last_frame" else "-"
            (line,) = ax.plot(xs, means, style, label=label)
            ax.fill_between(xs, lows, highs, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("predicted step")
        ax.set_ylabel(metric_registry.title(metric))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(spec["title"] + ("" if protocol == "default" else f" ({protocol})"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# Command line


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m vtjax.suite", description=__doc__.split("\n")[0]
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train, evaluate and report every run of a suite")
    run.add_argument("suite", help=f"a suite file or a name in configs/suites/ ({list_suites()})")
    run.add_argument("--out", required=True, help="output folder (run dirs and the report)")
    run.add_argument(
        "--seeds", default="", help="comma-separated training seeds (default: the suite's)"
    )
    run.add_argument("--only", default="", help="comma-separated groups, e.g. table3,table4")
    run.add_argument("--scale", default="cpu", help="cpu (default) or paper")
    run.add_argument(
        "--set",
        action="extend",
        nargs="+",
        default=[],
        metavar="SECTION.KEY=VALUE",
        help="override a field of every config, e.g. --set train.steps=100",
    )
    run.add_argument(
        "--no-wait",
        action="store_true",
        help="once other processes on --out hold all the unfinished runs, report and exit "
        "instead of waiting for them (docs/experiments.md: several processes on one folder)",
    )
    run.add_argument(
        "--no-ceilings",
        action="store_true",
        help="do not compute the groups' information ceilings (the report says so)",
    )
    report = sub.add_parser("report", help="rebuild OUT/report/ from the finished runs")
    report.add_argument("out", help="the folder of a suite run")
    return parser.parse_args(argv)


def _list(text: str) -> list[str]:
    return [item.strip() for item in text.split(",") if item.strip()]


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.command == "report":
            write_report(pathlib.Path(args.out))
            return 0
        try:
            seeds = [int(s) for s in _list(args.seeds)]
        except ValueError:
            raise SuiteError(f"--seeds {args.seeds!r}: give integers, e.g. --seeds 0,1,2") from None
        run_suite(
            args.suite,
            args.out,
            scale=args.scale,
            seeds=seeds,
            only=_list(args.only),
            overrides=args.set,
            wait=not args.no_wait,
            with_ceilings=not args.no_ceilings,
        )
    except KeyboardInterrupt:
        print("interrupted: rerun the same command to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
