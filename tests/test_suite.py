"""The suite runner end to end on the tiny CI suite: an uninterrupted run, and one killed inside
its second run (the first finished) and rerun, give the same report."""

import itertools
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import pytest

from vtjax import config as config_lib
from vtjax import stats, suite

ROOT = pathlib.Path(__file__).resolve().parent.parent


def overrides(tmp_path):
    return [f"data.synthetic_dir={tmp_path / 'data'}"]


def report_files(out: pathlib.Path) -> dict:
    folder = out / "report"
    return {
        name: (folder / name).read_text() for name in ("tables.json", "tables.md", "findings.md")
    }


def kill_inside_second_run(out: pathlib.Path, extra: list[str]) -> None:
    """Starts the suite in a subprocess and kills it (SIGKILL) once the second run has logged a
    training step, so the first run is finished and the second one is cut off mid-training."""
    command = [sys.executable, "-m", "vtjax.suite", "run", "ci", "--out", str(out), "--set", *extra]
    process = subprocess.Popen(
        command,
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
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


def test_interrupted_and_rerun_suite_gives_the_report_of_an_uninterrupted_one(tmp_path):
    extra = overrides(tmp_path)
    straight = tmp_path / "straight"
    report = suite.run_suite("ci", straight, overrides=extra)
    assert report["missing"] == []
    assert report["tables"]["tiny"]["evals"]["default"]["rows"][0]["seeds"] == 2
    verdicts = [f["verdict"] for f in report["findings"]]
    assert verdicts and all(v in stats.VERDICTS for v in verdicts)
    assert (straight / "report" / "tiny.png").is_file()

    cut = tmp_path / "cut"
    kill_inside_second_run(cut, extra)
    assert (cut / "runs" / "vision_action-seed0" / suite.DONE).is_file()
    assert not (cut / "runs" / "vision_only-seed0" / suite.DONE).is_file()
    partial = suite.write_report(cut)  # a partial suite reports what it has
    assert "vision_only-seed0" in partial["missing"]
    assert "Missing runs" in (cut / "report" / "findings.md").read_text()

    suite.run_suite("ci", cut, overrides=extra)
    assert report_files(cut) == report_files(straight)
    # A finished suite is not redone: a rerun trains nothing and rebuilds the same report.
    before = {p: p.stat().st_mtime for p in (cut / "runs").glob("*/" + suite.DONE)}
    suite.main(["report", str(cut)])
    suite.run_suite("ci", cut, overrides=extra)
    assert {p: p.stat().st_mtime for p in (cut / "runs").glob("*/" + suite.DONE)} == before
    assert report_files(cut) == report_files(straight)


def test_suite_files_and_options_are_checked(tmp_path):
    paper, _ = suite.load_suite("paper")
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
    runs = suite.plan(
        suite.settings_for("paper", scale="cpu", seeds=[0], only=None, overrides=[]), tmp_path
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
    assert len(suite.distinct(runs)) == 23
    # --only picks runs without renaming them: Table 2 alone still uses Table 1's run.
    table2 = suite.plan(
        suite.settings_for("paper", scale="cpu", seeds=[0], only=["table2"], overrides=[]),
        tmp_path,
    )
    assert [run.config_name for run in table2] == [f"context_{k}" for k in range(1, 6)]
    assert {run.workdir for run in table2} & {by_name["fusion_convlstm_cbam"].workdir}
    with pytest.raises(suite.SuiteError, match="the suite's groups"):
        suite.settings_for("ci", scale="cpu", seeds=None, only=["table9"], overrides=[])
    with pytest.raises(suite.SuiteError, match="scales"):
        suite.settings_for("ci", scale="gpu", seeds=None, only=None, overrides=[])
    bad = json.loads((suite.SUITES_DIR / "ci.json").read_text())
    bad["findings"][0]["comparisons"][0]["a"] = "tactile_only"
    with pytest.raises(suite.SuiteError, match="not a config of group"):
        suite.validate(bad, "ci.json")
    bad["groups"]["tiny"]["colour"] = "red"
    with pytest.raises(suite.SuiteError, match="unknown keys"):
        suite.validate(bad, "ci.json")
    settings = suite.settings_for("ci", scale="cpu", seeds=None, only=None, overrides=[])
    suite.record_settings(tmp_path, settings)
    with pytest.raises(suite.SuiteError, match="another set"):
        suite.record_settings(tmp_path, {**settings, "set": ["train.steps=9"]})
    grown = suite.record_settings(tmp_path, {**settings, "seeds": [5]})
    assert grown["seeds"] == [0, 1, 5]
    # Reworded texts are the same suite (and recorded); another config list is not.
    reworded = json.loads(json.dumps(settings["suite"]))
    reworded["description"] = "reworded"
    reworded["groups"]["tiny"]["title"] = "Tiny, reworded"
    kept = suite.record_settings(tmp_path, {**settings, "suite": reworded})
    assert kept["suite"]["groups"]["tiny"]["title"] == "Tiny, reworded"
    assert kept["seeds"] == [0, 1, 5]
    reworded["groups"]["tiny"]["configs"] = ["vision_action"]
    with pytest.raises(suite.SuiteError, match="another suite"):
        suite.record_settings(tmp_path, {**settings, "suite": reworded})
    # A scale (or group) may be named like a text field: it still counts.
    named = json.loads(json.dumps(settings["suite"]))
    named["scales"]["note"] = {"configs": "..", "set": ["train.steps=2"]}
    suite.record_settings(tmp_path / "named", {**settings, "suite": named})
    named["scales"]["note"]["set"] = ["train.steps=3"]
    with pytest.raises(suite.SuiteError, match="another suite"):
        suite.record_settings(tmp_path / "named", {**settings, "suite": named})
