"""The plan of a suite run: which (config, seed) runs and ceilings jobs, with which configs
(`plan`, `ceiling_jobs`), and OUT/suite.json, the settings a rerun must repeat
(`settings_for`, `record_settings`)."""

from __future__ import annotations

import dataclasses
import json
import pathlib

from vtjax import config as config_lib
from vtjax.config import Config
from vtjax.eval import evaluation
from vtjax.run import lock, rundata, rundir
from vtjax.suite.spec import CEILINGS_FILE, DONE, SHARED_LOCK, SuiteError, load_suite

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
    on (`ceiling_inputs`), computed once under the lock of `workdir` (`OUT/ceilings/<first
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


# Where a run's data lives, not what it is: a dataset moved (or a suite folder carried to
# another machine) changes these without changing any finished run.
DATA_LOCATIONS = ("data.root", "data.synthetic_dir")


def check_finished(runs: list[SuiteRun]) -> None:
    """SuiteError unless every finished run was trained with the config the suite gives it now,
    `DATA_LOCATIONS` aside. A finished run is not trained again, so a config file edited since
    (or a suite folder rerun from another checkout) would otherwise report the old run under
    the new config."""
    for run in runs:
        saved_file = run.workdir / "config.json"
        if not finished(run) or not saved_file.is_file():
            continue
        saved = config_lib.to_dict(config_lib.from_saved(json.loads(saved_file.read_text())))
        planned = config_lib.to_dict(run.config)
        changed = [
            f"{section}.{key}"
            for section, values in planned.items()
            if isinstance(values, dict)
            for key in values
            if saved.get(section, {}).get(key) != values[key]
            and f"{section}.{key}" not in DATA_LOCATIONS
        ]
        if changed:
            raise SuiteError(
                f"{run.workdir} was finished with another config than {run.config_name} gives "
                f"now ({', '.join(changed)} differ): the config file changed since it ran. "
                f"Move that run folder away to train it again, or pass another --out"
            )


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
    rundir.writable(out, "--out")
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
        # the configs are read beside this process's suite file (its checkout), and
        # `check_finished` refuses finished runs that they no longer describe
        settings = {
            **saved,
            "suite": settings["suite"],
            "suite_file": settings["suite_file"],
            "suite_dir": settings["suite_dir"],
            "seeds": seeds,
            "only": only,
        }
    rundir.write_atomically(path, json.dumps(settings, indent=1))
    return settings


# --------------------------------------------------------------------------------------------
# Running


def eval_dir(run: SuiteRun, protocol: str) -> pathlib.Path:
    occlude = True if protocol == "occluded" else run.config.data.occlude
    return evaluation.output_dir(run.workdir, run.config, run.config.eval.split, occlude)


def finished(run: SuiteRun | CeilingsJob) -> bool:
    return run.mark.is_file()


def ceiling_jobs(settings: dict, out: pathlib.Path, runs: list[SuiteRun]) -> list[CeilingsJob]:
    """The CeilingsJobs of the selected groups, one per distinct `ceiling_inputs` of their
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
        key = json.dumps(ceiling_inputs(configs[0]), sort_keys=True)
        if key in jobs:
            job = jobs[key]
            jobs[key] = dataclasses.replace(
                job, groups=(*job.groups, group), configs=(*job.configs, *configs)
            )
        else:
            folder = out / "ceilings" / group
            jobs[key] = CeilingsJob((group,), folder, names[0], configs, suite.get("ceilings", {}))
    return list(jobs.values())


def ceiling_inputs(config: Config) -> dict:
    """What a group's ceilings depend on: its data, evaluation and target."""
    fields = config_lib.to_dict(config)
    return {"data": fields["data"], "eval": fields["eval"], "target": config.model.target}


def generated_data(config: Config) -> bool:
    """Whether the config's dataset comes from the built-in generator (its dataset.json names
    one); anything else is recorded data."""
    path = rundata.dataset_root(config) / "dataset.json"
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(meta, dict) and isinstance(meta.get("generator"), dict)
