"""Running a suite: each planned run trained, evaluated and marked finished under its lock
(`execute`, `work_through`), then the ceilings, then the report (`run_suite`)."""

from __future__ import annotations

import json
import os
import pathlib
import socket
import time

from vtjax import ceilings, training
from vtjax import data as data_lib
from vtjax.eval import attribution, evaluation
from vtjax.progress import clock
from vtjax.run import lock, rundir
from vtjax.suite.plan import (
    CeilingsJob,
    SuiteRun,
    ceiling_inputs,
    ceiling_jobs,
    check_finished,
    distinct,
    eval_dir,
    finished,
    generated_data,
    plan,
    record_settings,
    settings_for,
)
from vtjax.suite.report import check_controls, write_report
from vtjax.suite.spec import DONE, POLL_SECONDS, PROTOCOLS


def execute_ceilings(job: CeilingsJob) -> dict:
    """Computes one group's ceilings and writes `job.mark`: `{"group", "config", "status",
    "seconds", "report"}` with status "computed" (report: the `vtjax.ceilings` report), or
    "recorded" / "unavailable" with the `reason` instead of a report. The caller holds the
    job's lock."""
    start = time.perf_counter()
    config = job.configs[0]
    entry = {"groups": list(job.groups), "config": job.config_name, "split": config.eval.split}
    differ = any(ceiling_inputs(other) != ceiling_inputs(config) for other in job.configs)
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
        entry.update(
            status="unavailable" if generated_data(config) else "recorded", reason=str(err)
        )
    entry["seconds"] = round(time.perf_counter() - start, 1)
    job.workdir.mkdir(parents=True, exist_ok=True)
    rundir.write_atomically(job.mark, json.dumps(entry, indent=1))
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
    rundir.write_atomically(run.workdir / DONE, json.dumps(mark))
    return mark


def work_through(runs: list[SuiteRun] | list[CeilingsJob], *, wait: bool = True) -> dict[str, dict]:
    """Executes every unfinished run (or CeilingsJob) that no other process holds, in suite
    order, pass after pass, until every run is finished or, without `wait`, until the others
    hold all the rest; returns what the others hold (`{run name: its lock file's JSON}`, empty
    when all finished).

    A run is executed under its run directory's lock (`vtjax.run.lock`), so processes on one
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
    check_finished(runs)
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
