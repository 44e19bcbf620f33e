"""The suite runner end to end on the tiny CI suite: an uninterrupted run, one killed inside its
second run (the first finished) and rerun, and two processes sharing one output folder give the
same report; a run held by another process is skipped and taken over once its holder ends; a
run with no intact checkpoint stops the suite with one error line."""

import itertools
import json
import os
import pathlib
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from vtjax import ceilings, training
from vtjax import config as config_lib
from vtjax.eval import stats
from vtjax.run import rundata
from vtjax.suite import __main__ as suite_cli
from vtjax.suite import plan, runner, spec
from vtjax.suite import report as suite_report

ROOT = pathlib.Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def suite_command(out: pathlib.Path, extra: list[str], *options: str) -> list[str]:
    command = [sys.executable, "-m", "vtjax.suite", "run", "ci", "--out", str(out), *options]
    return [*command, "--set", *extra]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """(OUT, overrides) of the CI suite run uninterrupted by one process: the report the other
    ways of running it must give."""
    base = tmp_path_factory.mktemp("straight")
    extra = [f"data.synthetic_dir={base / 'data'}"]
    runner.run_suite("ci", base / "out", overrides=extra)
    return base / "out", extra


def report_files(out: pathlib.Path) -> dict:
    folder = out / "report"
    return {
        name: (folder / name).read_text() for name in ("tables.json", "tables.md", "findings.md")
    }


def kill_inside_second_run(out: pathlib.Path, extra: list[str]) -> None:
    """Starts the suite in a subprocess and kills it (SIGKILL) once the second run has logged a
    training step, so the first run is finished and the second one is cut off mid-training."""
    process = subprocess.Popen(
        suite_command(out, extra),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
    )
    second = out / "runs" / "vision_only-seed0" / "metrics.jsonl"
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline and process.poll() is None:
            if second.is_file() and '"train"' in second.read_text():
                break
            time.sleep(0.2)
        assert process.poll() is None, "the suite ended before it could be killed"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()


def test_interrupted_and_rerun_suite_gives_the_report_of_an_uninterrupted_one(straight, tmp_path):
    straight, extra = straight
    report = json.loads((straight / "report" / "tables.json").read_text())
    assert report["missing"] == []
    assert report["tables"]["tiny"]["evals"]["default"]["rows"][0]["seeds"] == 2
    verdicts = [f["verdict"] for f in report["findings"]]
    assert verdicts and all(v in stats.VERDICTS for v in verdicts)
    assert (straight / "report" / "tiny.png").is_file()

    cut = tmp_path / "cut"
    kill_inside_second_run(cut, extra)
    assert (cut / "runs" / "vision_action-seed0" / spec.DONE).is_file()
    assert not (cut / "runs" / "vision_only-seed0" / spec.DONE).is_file()
    partial = suite_report.write_report(cut)  # a partial suite reports what it has
    assert "vision_only-seed0" in partial["missing"]
    assert "Missing runs" in (cut / "report" / "findings.md").read_text()

    runner.run_suite("ci", cut, overrides=extra)
    assert report_files(cut) == report_files(straight)
    # A finished suite is not redone: a rerun trains nothing and rebuilds the same report.
    before = {p: p.stat().st_mtime for p in (cut / "runs").glob("*/" + spec.DONE)}
    suite_cli.main(["report", str(cut)])
    runner.run_suite("ci", cut, overrides=extra)
    assert {p: p.stat().st_mtime for p in (cut / "runs").glob("*/" + spec.DONE)} == before
    assert report_files(cut) == report_files(straight)


def test_a_finished_run_whose_config_changed_since_stops_the_suite(straight, tmp_path):
    """A finished run is never trained again, so a run folder trained with another config than
    the suite now gives it (a config file edited since) stops the rerun with one error naming
    the folder and the changed field, before anything is trained or reported. Where its data
    lived (`plan.DATA_LOCATIONS`) is not part of what a run is, so it is not named."""
    straight, extra = straight
    out = tmp_path / "out"
    shutil.copytree(straight, out)
    run = out / "runs" / "vision_action-seed0"
    saved = json.loads((run / "config.json").read_text())
    saved["model"]["num_kernels"] += 1
    saved["data"]["synthetic_dir"] = str(tmp_path / "moved" / "synthetic")
    saved["data"]["root"] = str(tmp_path / "moved" / "recorded")
    (run / "config.json").write_text(json.dumps(saved))
    report = (out / "report" / "tables.json").read_text()
    with pytest.raises(
        spec.SuiteError, match=r"vision_action-seed0 was finished .*model\.num_kernels"
    ) as refused:
        runner.run_suite("ci", out, overrides=extra)
    assert re.search(r"\(([^)]*) differ\)", str(refused.value))[1] == "model.num_kernels"
    assert (out / "report" / "tables.json").read_text() == report


def test_suite_files_and_options_are_checked(tmp_path):
    paper, _ = spec.load_suite("paper")
    assert set(paper["groups"]) == {
        "table1",
        "table2",
        "table3",
        "table4",
        "occlusion",
        "occlusion_action",
        "control_touch_vision",
        "control_vision_touch",
    }
    runs = plan.plan(
        plan.settings_for("paper", scale="cpu", seeds=[0], only=None, overrides=[]), tmp_path
    )
    assert len(runs) == 24
    # Two names share a run exactly when their resolved configs are equal (Table 2's 4 context
    # frames is Table 1's proposed fusion); the shared run is trained once.
    for a, b in itertools.combinations(runs, 2):
        same = {**config_lib.to_dict(a.config), "name": ""} == {
            **config_lib.to_dict(b.config),
            "name": "",
        }
        assert (a.workdir == b.workdir) == same, (a.config_name, b.config_name)
    by_name = {run.config_name: run for run in runs}
    assert by_name["context_4"].workdir == by_name["fusion_convlstm_cbam"].workdir
    assert len(plan.distinct(runs)) == 23
    # --only picks runs without renaming them: Table 2 alone still uses Table 1's run.
    table2 = plan.plan(
        plan.settings_for("paper", scale="cpu", seeds=[0], only=["table2"], overrides=[]),
        tmp_path,
    )
    assert [run.config_name for run in table2] == [f"context_{k}" for k in range(1, 6)]
    assert {run.workdir for run in table2} & {by_name["fusion_convlstm_cbam"].workdir}
    with pytest.raises(spec.SuiteError, match="the suite's groups"):
        plan.settings_for("ci", scale="cpu", seeds=None, only=["table9"], overrides=[])
    with pytest.raises(spec.SuiteError, match="scales"):
        plan.settings_for("ci", scale="gpu", seeds=None, only=None, overrides=[])
    bad = json.loads((spec.SUITES_DIR / "ci.json").read_text())
    bad["findings"][0]["comparisons"][0]["a"] = "tactile_only"
    with pytest.raises(spec.SuiteError, match="not a config of group"):
        spec.validate(bad, "ci.json")
    bad["groups"]["tiny"]["colour"] = "red"
    with pytest.raises(spec.SuiteError, match="unknown keys"):
        spec.validate(bad, "ci.json")
    settings = plan.settings_for("ci", scale="cpu", seeds=None, only=None, overrides=[])
    plan.record_settings(tmp_path, settings)
    with pytest.raises(spec.SuiteError, match="another set"):
        plan.record_settings(tmp_path, {**settings, "set": ["train.steps=9"]})
    grown = plan.record_settings(tmp_path, {**settings, "seeds": [5]})
    assert grown["seeds"] == [0, 1, 5]
    # Reworded texts are the same suite (and recorded); another config list is not.
    reworded = json.loads(json.dumps(settings["suite"]))
    reworded["description"] = "reworded"
    reworded["groups"]["tiny"]["title"] = "Tiny, reworded"
    kept = plan.record_settings(tmp_path, {**settings, "suite": reworded})
    assert kept["suite"]["groups"]["tiny"]["title"] == "Tiny, reworded"
    assert kept["seeds"] == [0, 1, 5]
    reworded["groups"]["tiny"]["configs"] = ["vision_action"]
    with pytest.raises(spec.SuiteError, match="another suite"):
        plan.record_settings(tmp_path, {**settings, "suite": reworded})
    # A scale (or group) may be named like a text field: it still counts.
    named = json.loads(json.dumps(settings["suite"]))
    named["scales"]["note"] = {"configs": "..", "set": ["train.steps=2"]}
    plan.record_settings(tmp_path / "named", {**settings, "suite": named})
    named["scales"]["note"]["set"] = ["train.steps=3"]
    with pytest.raises(spec.SuiteError, match="another suite"):
        plan.record_settings(tmp_path / "named", {**settings, "suite": named})


def trained_steps(workdir: pathlib.Path) -> list[int]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return [row["step"] for row in rows if row["split"] == "train"]


# Holds the lock of the run directory argv[1] and rewrites its lock file to name a process on
# another host (pid argv[2], which is not alive here): only the flock says the lock is held.
FOREIGN_HOLDER = """
import json, os, sys, time
from vtjax.run import lock
hold = lock.WorkdirLock(sys.argv[1])
hold.acquire()
with open(hold.path, "r+") as file:
    file.truncate()
    file.write(json.dumps({"pid": int(sys.argv[2]), "host": "node-b", "started": "",
                           "command": "python -m vtjax.suite run ci"}))
print("held", flush=True)
time.sleep(600)
"""


class Suite:
    """A suite subprocess whose stdout and stderr are read line by line as they come (a thread
    each), so a test can wait for a line while it runs, and two of them never block each other
    on a full pipe."""

    def __init__(self, out: pathlib.Path, extra: list[str], *options: str):
        command = suite_command(out, extra, *options)
        self.process = subprocess.Popen(
            command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV
        )
        self.lines = {"stdout": [], "stderr": []}
        self.readers = [
            threading.Thread(target=self._read, args=(stream, self.lines[name]), daemon=True)
            for name, stream in (("stdout", self.process.stdout), ("stderr", self.process.stderr))
        ]
        for reader in self.readers:
            reader.start()

    @staticmethod
    def _read(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)

    def printed(self, start: str) -> bool:
        return any(line.startswith(start) for line in list(self.lines["stdout"]))

    def finish(self, timeout: float) -> tuple[str, str]:
        """(stdout, stderr) once the process has ended; asserts that it succeeded."""
        self.process.wait(timeout=timeout)
        for reader in self.readers:
            reader.join()
        stdout, stderr = ("".join(self.lines[name]) for name in ("stdout", "stderr"))
        assert self.process.returncode == 0, stderr
        assert "Traceback" not in stderr
        return stdout, stderr

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait()


def done_runs(stdout: str) -> set[str]:
    """The runs a suite process says it finished."""
    return {line.split(" done: ")[0] for line in stdout.splitlines() if " done: train " in line}


def test_processes_on_one_folder_split_the_runs_leave_a_held_one_and_give_one_processs_report(
    straight, tmp_path
):
    """One output folder, whose run vision_action-seed0 is held by a process on another host.
    A process that does not wait (--seeds 0 --no-wait) does the free seed-0 run and leaves the
    held one to its holder, without stealing it. Then two processes started together split the
    other runs between them, wait for the held run, and one of them takes it over once its
    holder has ended. Every run is trained once, by the process its mark names, and the report
    is that of one process running the suite uninterrupted."""
    straight, extra = straight
    out = tmp_path / "out"
    held, free = out / "runs" / "vision_action-seed0", out / "runs" / "vision_only-seed0"
    gone = subprocess.Popen(["true"])
    gone.wait()  # its pid no longer runs here
    holder = subprocess.Popen(
        [sys.executable, "-c", textwrap.dedent(FOREIGN_HOLDER), str(held), str(gone.pid)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env=ENV,
    )
    started = []
    try:
        assert holder.stdout.readline().strip() == "held"
        # Without waiting: the free run is done, the held one left to its holder, not stolen.
        started.append(first := Suite(out, extra, "--seeds", "0", "--no-wait"))
        first_stdout, _ = first.finish(timeout=600)
        skips = [line for line in first_stdout.splitlines() if line.startswith("skip ")]
        assert len(skips) == 1 and skips[0].startswith("skip vision_action-seed0: held by pid")
        assert "on host node-b" in skips[0]
        assert "left to the processes that hold them: vision_action-seed0" in first_stdout
        assert (free / spec.DONE).is_file() and not (held / spec.DONE).exists()
        assert not (held / "metrics.jsonl").exists()
        assert json.loads((held / ".vtjax.run.lock").read_text())["host"] == "node-b"
        tables = json.loads((out / "report" / "tables.json").read_text())
        assert tables["missing"] == ["vision_action-seed0"]

        # Two processes that wait: they look again, and take the run over once its holder ends.
        pair = [Suite(out, extra) for _ in range(2)]
        started += pair
        waiting = "waiting for the other processes to finish vision_action-seed0"
        deadline = time.monotonic() + 900
        while not any(process.printed(waiting) for process in pair):
            assert all(process.process.poll() is None for process in pair), "one ended early"
            assert time.monotonic() < deadline, "neither process waited for the held run"
            time.sleep(0.2)
        holder.kill()
        holder.wait()
        outputs = [process.finish(timeout=900) for process in pair]
    finally:
        holder.kill()
        holder.wait()
        for process in started:
            process.kill()
    takers = [k for k, (_, stderr) in enumerate(outputs) if "taking over the stale lock" in stderr]
    assert len(takers) == 1 and "node-b" in outputs[takers[0]][1]
    # Each process names the runs it finished; each run's mark names the process that did.
    done = [done_runs(first_stdout)] + [done_runs(stdout) for stdout, _ in outputs]
    assert done[0] == {"vision_only-seed0"}
    assert "vision_action-seed0" in done[1 + takers[0]]
    settings = json.loads((out / "suite.json").read_text())
    names = {run.name for run in plan.distinct(plan.plan(settings, out))}
    assert len(names) == 4
    assert done[1] and done[2] and not done[1] & done[2] and not done[0] & (done[1] | done[2])
    assert done[0] | done[1] | done[2] == names
    steps = json.loads((straight / "runs" / "vision_action-seed0" / "config.json").read_text())
    steps = steps["train"]["steps"]
    for process, runs in zip([first, *pair], done, strict=True):
        for name in runs:
            mark = json.loads((out / "runs" / name / spec.DONE).read_text())
            assert (mark["pid"], mark["host"]) == (process.process.pid, socket.gethostname())
            # Trained once, by that process: every step logged once, none redone.
            assert trained_steps(out / "runs" / name) == list(range(1, steps + 1))
            assert not (out / "runs" / name / "metrics.orphaned.jsonl").exists()
    assert json.loads((out / "report" / "tables.json").read_text())["missing"] == []
    assert report_files(out) == report_files(straight)


def test_a_run_with_no_intact_checkpoint_stops_the_suite_with_one_error_line(straight, tmp_path):
    _, extra = straight
    out = tmp_path / "out"
    settings = plan.settings_for("ci", scale="cpu", seeds=[0], only=None, overrides=extra)
    first = plan.distinct(plan.plan(settings, out))[0]
    training.train(first.config, first.workdir)
    steps = [step for step in (first.workdir / "checkpoints").glob("*/*") if step.is_dir()]
    assert steps
    for step in steps:  # every checkpoint damaged: its step folder emptied
        shutil.rmtree(step)
        step.mkdir()
    result = subprocess.run(
        suite_command(out, extra, "--seeds", "0"),
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=600,
    )
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    errors = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "no intact checkpoint" in errors[0], result.stderr
    assert not (first.workdir / spec.DONE).exists()


def test_processes_starting_together_record_every_ones_seeds(tmp_path):
    """suite.json is read, merged and written under OUT's shared lock: of 16 starts at once, each
    adding its own seed, none is lost (threads take the flock on their own open files, as
    processes do)."""
    settings = plan.settings_for("ci", scale="cpu", seeds=None, only=None, overrides=[])
    barrier = threading.Barrier(16)

    def start(seed: int) -> None:
        barrier.wait()
        plan.record_settings(tmp_path, {**settings, "seeds": [seed]})

    threads = [threading.Thread(target=start, args=(100 + k,)) for k in range(16)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    recorded = json.loads((tmp_path / "suite.json").read_text())
    assert sorted(recorded["seeds"]) == list(range(100, 116))


def local_suite(tmp_path: pathlib.Path, out: pathlib.Path, straight: pathlib.Path) -> pathlib.Path:
    """A copy of the straight suite run whose suite (the CI suite with ceilings on and an action
    control) is a file in tmp_path; returns that file. Every run is finished: nothing trains."""
    shutil.copytree(straight, out)
    shutil.rmtree(out / "ceilings", ignore_errors=True)
    shutil.rmtree(out / "report")
    local = json.loads((spec.SUITES_DIR / "ci.json").read_text())
    local["ceilings"] = {"samples": 4, "keep": 2}
    for scale in local["scales"].values():  # configs resolve beside the suite file: point home
        scale["configs"] = str((spec.SUITES_DIR / scale["configs"]).resolve())
    local["controls"] = [
        {
            "control": "act",
            "group": "tiny",
            "sense": "action",
            "with": "vision_action",
            "without": "vision_only",
        }
    ]
    path = tmp_path / "local.json"
    path.write_text(json.dumps(local))
    settings = json.loads((out / "suite.json").read_text())
    (out / "suite.json").write_text(json.dumps({**settings, "suite": local}))
    return path


def per_trial_scores(out: pathlib.Path, config: str, seed: int) -> dict[str, float]:
    """{trial: moving-region MAE} of one finished run, read from its attribution.json."""
    found = list((out / "runs" / f"{config}-seed{seed}").glob("eval*/**/attribution.json"))
    assert len(found) == 1, found
    report = json.loads(found[0].read_text())
    values = report["variants"]["model"]["mae_moving"]["per_trial"]
    return dict(zip(report["trials"], values, strict=True))


def fake_ceilings(calls: list):
    """A stand-in for ceilings.ceilings: a hand-made report in its documented layout, the
    oracles' per-trial errors fixed numbers (no rendering), over the split's trials."""

    def compute(config, *, split, samples, keep, seed, workers):
        calls.append((config.name, split, samples, keep))
        run_data = rundata.setup_data(config, rundata.dataset_root(config))
        trials = list(run_data.splits[split])
        errors = {"full": 0.01, "no_condition": 0.012, "no_action": 0.02, "none": 0.025}
        errors["copy_last_frame"] = 0.05
        variants = {}
        for k, (oracle, base) in enumerate(errors.items()):
            per_trial = [base + 0.001 * (i + k) for i in range(len(trials))]
            variants[oracle] = {
                score: {
                    "per_trial_step": [[v] * (config.data.seq_len - 1) for v in per_trial],
                    "per_trial": per_trial,
                    "mean": float(np.mean(per_trial)),
                }
                for score in ceilings.SCORES
            }
        return {
            "split": split,
            "trials": trials,
            "windows": [1] * len(trials),
            "steps": config.data.seq_len - 1,
            "context_frames": config.eval.context_frames,
            "target": config.model.target,
            "condition": "tactile",
            "samples": samples,
            "keep": keep,
            "seed": seed,
            "dataset": "fake",
            "variants": variants,
            "gaps": ceilings.gaps(variants),
            "ess": {oracle: 1.0 for oracle in ceilings.ORACLES},
            "definitions": {},
        }

    return compute


def test_controls_json_holds_the_ceiling_gap_the_trained_gap_and_the_share(
    straight, tmp_path, monkeypatch
):
    straight, extra = straight
    out = tmp_path / "out"
    path = local_suite(tmp_path, out, straight)
    calls = []
    monkeypatch.setattr(ceilings, "ceilings", fake_ceilings(calls))
    runner.run_suite(path, out, overrides=extra)
    runner.run_suite(path, out, overrides=extra)  # cached: computed once
    assert calls == [("vision_action", "test", 4, 2)]

    cached = json.loads((out / "ceilings" / "tiny" / spec.CEILINGS_FILE).read_text())
    oracle = {
        name: np.mean(cached["report"]["variants"][name]["mae_moving"]["per_trial"])
        for name in ceilings.ORACLES
    }
    # vision_action has no condition sense: action's gain is the no-condition oracles' gap.
    ceiling_gap = oracle["none"] - oracle["no_condition"]
    differences = []
    for seed_with, seed_without in itertools.product([0, 1], repeat=2):  # seeds crossed
        with_ = per_trial_scores(out, "vision_action", seed_with)
        without = per_trial_scores(out, "vision_only", seed_without)
        differences += [without[t] - with_[t] for t in with_]
    model_gap = np.mean(differences)

    controls = json.loads((out / "report" / "controls.json").read_text())
    assert len(controls) == 1
    (control,) = controls
    assert set(control) == {"control", "sense", "ceiling_gap", "model_gap", "recovered"}
    assert set(control["model_gap"]) == {"mean", "low", "high"}
    assert (control["control"], control["sense"]) == ("act", "action")
    assert control["ceiling_gap"] == pytest.approx(ceiling_gap, rel=1e-9)
    assert control["model_gap"]["mean"] == pytest.approx(model_gap, rel=1e-9, abs=1e-12)
    assert control["model_gap"]["low"] <= model_gap <= control["model_gap"]["high"]
    assert control["recovered"] == pytest.approx(model_gap / ceiling_gap, rel=1e-9, abs=1e-12)

    table = json.loads((out / "report" / "tables.json").read_text())["tables"]["tiny"]
    rows = table["ceilings"]
    assert rows["status"] == "computed"
    for name in ceilings.ORACLES:
        assert rows["oracles"][name]["mean"] == pytest.approx(oracle[name], rel=1e-9)
    (pair,) = rows["pairs"]
    named = [pair[k] for k in ("input", "with", "without")]
    assert named == ["action", "vision_action", "vision_only"]
    assert pair["oracle_gap"]["mean"] == pytest.approx(ceiling_gap, rel=1e-9)
    assert pair["recovered"] == pytest.approx(control["recovered"], rel=1e-9)
    tables = (out / "report" / "tables.md").read_text()
    assert "| full information | " in tables and "| without both | " in tables
    assert "| action | vision_action | vision_only | " in tables


def test_recorded_data_reports_no_ceilings_without_failing(straight, tmp_path):
    straight, extra = straight
    out = tmp_path / "out"
    path = local_suite(tmp_path, out, straight)
    (generated,) = [p for p in (straight.parent / "data").iterdir() if p.is_dir()]
    recorded = tmp_path / "recorded"
    shutil.copytree(generated, recorded)
    meta = json.loads((recorded / "dataset.json").read_text())
    del meta["generator"]  # what recorded data lacks: the generator that knows its state
    (recorded / "dataset.json").write_text(json.dumps(meta))
    overrides = [*extra, f"data.root={recorded}"]
    settings = json.loads((out / "suite.json").read_text())
    (out / "suite.json").write_text(json.dumps({**settings, "set": overrides}))

    runner.run_suite(path, out, overrides=overrides)  # the real ceilings.ceilings
    cached = json.loads((out / "ceilings" / "tiny" / spec.CEILINGS_FILE).read_text())
    assert cached["status"] == "recorded" and "report" not in cached
    tables = (out / "report" / "tables.md").read_text()
    assert "Information ceilings: recorded data: no ceilings" in tables
    assert "| vision_action | 2 | " in tables  # the models' table is still there
    (control,) = json.loads((out / "report" / "controls.json").read_text())
    assert control["ceiling_gap"] is None and control["recovered"] is None
    assert control["model_gap"] is not None


def test_controls_are_checked():
    paper, _ = spec.load_suite("paper")
    bad = json.loads(json.dumps(paper))
    bad["controls"][0]["with"] = "vision_only"
    with pytest.raises(spec.SuiteError, match="not a config of group"):
        spec.validate(bad, "paper.json")
    bad = json.loads(json.dumps(paper))
    bad["controls"][0]["sense"] = "smell"
    with pytest.raises(spec.SuiteError, match="choose from"):
        spec.validate(bad, "paper.json")
    bad = json.loads(json.dumps(paper))
    bad["controls"][1]["colour"] = "red"
    with pytest.raises(spec.SuiteError, match="unknown keys"):
        spec.validate(bad, "paper.json")
    settings = plan.settings_for("paper", scale="cpu", seeds=[0], only=None, overrides=[])
    runs = plan.plan(settings, pathlib.Path("unused"))
    suite_report.check_controls(paper, runs)  # p1 and p2 differ by their sense alone
    swapped = json.loads(json.dumps(paper))
    control = swapped["controls"][0]
    control["with"], control["without"] = control["without"], control["with"]
    with pytest.raises(spec.SuiteError, match="must differ by tactile alone"):
        suite_report.check_controls(swapped, runs)
    # Groups whose first configs share data, evaluation and target share one computation.
    jobs = plan.ceiling_jobs(settings, pathlib.Path("unused"), runs)
    first = {}
    for run in runs:
        first.setdefault(run.config_name, config_lib.to_dict(run.config))
    inputs = {
        group: json.dumps(
            [first[spec["configs"][0]][k] for k in ("data", "eval")]
            + [first[spec["configs"][0]]["model"]["target"]]
        )
        for group, spec in paper["groups"].items()
    }
    assert sorted(g for job in jobs for g in job.groups) == sorted(paper["groups"])
    for job in jobs:
        assert len({inputs[g] for g in job.groups}) == 1
    assert len(jobs) == len(set(inputs.values())) < len(paper["groups"])
    bad = json.loads(json.dumps(paper))
    bad["ceilings"] = {"samples": 4, "keep": 8}
    with pytest.raises(spec.SuiteError, match="keep must be in 1..samples"):
        spec.validate(bad, "paper.json")
    bad["ceilings"] = {"draws": 4}
    with pytest.raises(spec.SuiteError, match="unknown keys"):
        spec.validate(bad, "paper.json")


def test_a_condition_fed_differently_is_still_one_input_apart_from_none():
    """The with-sense side of a pair may feed its sense its own way (condition_next,
    condition_skip: fields that mean nothing without a condition); two configs that both have
    a condition sense, or that differ in anything else too, are not one input apart."""
    configs = pathlib.Path(__file__).resolve().parents[2] / "configs"
    with_ = config_lib.load(configs / "vision_tactile_action.json")
    without = config_lib.load(configs / "vision_action.json")
    fed = config_lib.replace(with_, model={"condition_next": True, "condition_skip": True})
    imprint = config_lib.replace(with_, model={"condition_imprint": True})
    for pair in ((with_, without), (fed, without), (without, fed), (imprint, without)):
        input_, used, unused = suite_report.one_input_apart(*pair)
        assert input_ == "condition" and used.model.condition == "tactile"
        assert unused.model.condition == "none"
    assert suite_report.one_input_apart(fed, with_) is None  # both have touch
    wider = config_lib.replace(fed, model={"width": 0.5})
    assert suite_report.one_input_apart(wider, without) is None
    assert suite_report.one_input_apart(
        with_, config_lib.replace(with_, model={"use_action": False})
    )


def test_a_finding_contradicted_below_the_margin_says_so():
    """`better` contradicted by an interval below 0 reads "opposite side"; by one between 0
    and the margin, "below the margin" (stats.verdict's equivalence bound)."""
    from vtjax.suite import markdown

    def comparison(low, high, margin=0.002):
        verdict = stats.verdict("better", low, high, margin)
        gain = {"mean": (low + high) / 2, "low": low, "high": high, "seeds": 2}
        return {
            "a": "A",
            "b": "B",
            "expect": "better",
            "margin": margin,
            "improvement": gain,
            "verdict": verdict,
        }

    below = comparison(-0.0004, 0.0004)
    opposite = comparison(-0.004, -0.001)
    assert below["verdict"] == opposite["verdict"] == "contradicted"
    assert comparison(0.0001, 0.0004)["verdict"] == "reproduced"
    text = markdown.sentence({"verdict": "contradicted", "comparisons": [below]})
    assert "below the margin" in text and "opposite" not in text
    text = markdown.sentence({"verdict": "contradicted", "comparisons": [opposite]})
    assert "opposite side" in text and "margin" not in text


def test_an_inconclusive_finding_says_what_more_seeds_would_do():
    """The report's projection (`stats.seeds_to_decide`) reaches the finding's sentence: a
    seed count for a comparison that more trainings would decide, and "any number of seeds"
    for one whose test trials alone keep it undecided."""
    from vtjax.suite import markdown, report

    rng = np.random.default_rng(0)
    shared = rng.normal(0.05, 0.01, 7)  # [N]: what both configs find hard
    noise = rng.normal(0, 1e-4, (4, 2, 7))
    trainings = np.array([[0.004], [-0.004]])  # [S, 1]: seeds that differ a lot
    per_trial = rng.normal(0, 0.01, 7)  # trials on which the configs differ a lot
    pairs = {
        "X": (shared + trainings + noise[0], shared + 0.0003 - trainings + noise[1]),
        "Y": (shared + per_trial + noise[2], shared + noise[3]),
    }
    results = []
    for name, (a, b) in pairs.items():
        scores = {
            (config, "default"): [
                {
                    "trials": [f"t{i}" for i in range(7)],
                    "variants": {"model": {"mae": {"per_trial": list(row)}}},
                }
                for row in cells
            ]
            for config, cells in ((f"{name}a", a), (f"{name}b", b))
        }
        spec = {"a": f"{name}a", "b": f"{name}b", "expect": "at_least_as_good", "metric": "mae"}
        results.append(report.comparison_result(spec, scores))
    assert [r["verdict"] for r in results] == ["inconclusive", "inconclusive"]
    projected = results[0]["seeds_to_decide"]
    assert projected["seeds"] is not None and results[1]["seeds_to_decide"]["seeds"] is None
    text = markdown.sentence({"verdict": "inconclusive", "comparisons": results})
    assert f"Xa vs Xb would need about {projected['seeds']} seeds per config" in text
    assert "Ya vs Yb would stay undecided with any number of seeds on these 7 test trials" in text
