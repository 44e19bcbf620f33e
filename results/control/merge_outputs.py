"""Merges benchmark output folders of the same task (`python -m vtjax.control eval` run once per
model on the same episodes) into one summary.json, comparisons.json and table.md, with the
benchmark's own functions (results/control/README.md).

    python results/control/merge_outputs.py DIR [DIR ...] OUT
"""

import json
import pathlib
import sys

from vtjax.control import benchmark

folders = [pathlib.Path(f) for f in sys.argv[1:-1]]
out = pathlib.Path(sys.argv[-1])
results, task, settings = {}, None, None
for f in folders:
    run = json.loads((f / "run.json").read_text())
    t = benchmark.Task(**{**run["task"], "goal_range_mm": tuple(run["task"]["goal_range_mm"])})
    if task is not None and (t, run["settings"]) != (task, settings):
        sys.exit(f"error: {f}/run.json: another task or planner settings than {folders[0]}'s")
    task, settings = t, run["settings"]
    results.update(json.loads((f / "episodes.json").read_text()))
summary = benchmark.summarise(results, task)
(out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
(out / "comparisons.json").write_text(json.dumps(benchmark.comparisons(results), indent=2) + "\n")
(out / "table.md").write_text(benchmark.format_table(summary, task))
print(benchmark.format_table(summary, task))
