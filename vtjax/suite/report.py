"""The suite's report, rebuilt from the finished runs alone: per-trial scores collected over
seeds, each group's table, the ceilings and positive controls, the findings' verdicts and the
per-step figures (`write_report`, OUT/report/)."""

from __future__ import annotations

import itertools
import json
import pathlib

import numpy as np

from vtjax import ceilings
from vtjax import config as config_lib
from vtjax.config import Config
from vtjax.eval import ablations, metric_registry, stats
from vtjax.run import lock, rundir
from vtjax.suite.markdown import findings_markdown, tables_markdown
from vtjax.suite.plan import (
    CeilingsJob,
    SuiteRun,
    ceiling_jobs,
    distinct,
    eval_dir,
    finished,
    plan,
    selected_groups,
)
from vtjax.suite.spec import CEILING_METRIC, CEILINGS_FILE, DONE, SHARED_LOCK, SuiteError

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
    "condition" (one has a condition sense, the other `model.condition="none"`; the first may
    also feed it differently, `config.CONDITION_FEEDS`, which mean nothing without one) or "action"
    (`model.use_action`); None otherwise."""
    da = {**config_lib.to_dict(a), "name": ""}
    db = {**config_lib.to_dict(b), "name": ""}
    ma, mb = da.pop("model"), db.pop("model")
    if da != db:
        return None
    differ = {key for key in ma if ma[key] != mb[key]}
    if "condition" in differ and differ <= {"condition", *config_lib.CONDITION_FEEDS}:
        if "none" not in (a.model.condition, b.model.condition):
            return None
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
        return {**result, "verdict": "missing", "improvement": None, "seeds_to_decide": None}
    va, vb = aligned(a, b)
    higher = metric_registry.higher_is_better(metric)
    gain = stats.improvement(va, vb, higher_is_better=higher)
    margin = comparison.get("margin", stats.MARGIN) * abs(float(vb.mean()))
    verdict = stats.verdict(comparison["expect"], gain.low, gain.high, margin, gain.seeds)
    projection = None
    if verdict == "inconclusive" and gain.seeds >= stats.MIN_SEEDS and gain.trials >= 2:
        sign = -1.0 if higher else 1.0  # seeds_to_decide takes lower-is-better scores
        projection = stats.seeds_to_decide(
            sign * va, sign * vb, comparison["expect"], margin
        ).as_dict()
    return {
        **result,
        "improvement": gain.as_dict(),
        "relative": gain.mean / float(vb.mean()),
        "margin": margin,
        "verdict": verdict,
        "seeds_to_decide": projection,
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
    rundir.write_atomically(folder / "tables.json", json.dumps(report, indent=1))
    rundir.write_atomically(folder / "tables.md", tables_markdown(report))
    rundir.write_atomically(folder / "findings.md", findings_markdown(report))
    controls = controls_result(jobs, suite, groups, configs, scores)
    rundir.write_atomically(folder / "controls.json", json.dumps(controls, indent=1))
    for group in groups:
        if suite["groups"][group].get("figure"):
            plot_group(folder / f"{suite['groups'][group]['figure']}.png", suite, group, scores)
    timings = {
        run.name: json.loads((run.workdir / DONE).read_text()) for run in runs if finished(run)
    }
    rundir.write_atomically(folder / "timing.json", json.dumps(timings, indent=1))
    print(f"wrote {folder}/ ({len(runs) - len(missing)} of {len(runs)} runs finished)")
    return report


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
