"""Merges benchmark output folders of the same task and planner settings (`python -m
vtjax.control eval` run once per model on the same episodes) into one summary.json,
comparisons.json and table.md, with the benchmark's own functions (results/control/README.md).
`--episodes N` keeps episodes 0..N-1 of every planner, so that folders of different lengths
are compared on the episodes they share.

    python results/control/merge_outputs.py DIR [DIR ...] --out OUT [--episodes N]
"""

import argparse
import json
import pathlib
import sys

from vtjax.control import benchmark


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("folders", nargs="+", type=pathlib.Path)
    parser.add_argument("--out", required=True, type=pathlib.Path)
    parser.add_argument("--episodes", type=int)
    args = parser.parse_args()
    results, task, settings = {}, None, None
    for folder in args.folders:
        run = json.loads((folder / "run.json").read_text())
        found = benchmark.Task(
            **{**run["task"], "goal_range_mm": tuple(run["task"]["goal_range_mm"])}
        )
        if task is not None and (found, run["settings"]) != (task, settings):
            sys.exit(
                f"error: {folder}/run.json: another task or planner settings than "
                f"{args.folders[0]}'s; merge only runs of one task"
            )
        task, settings = found, run["settings"]
        for name, episodes in json.loads((folder / "episodes.json").read_text()).items():
            if args.episodes is not None and len(episodes) < args.episodes:
                sys.exit(
                    f"error: {folder}: {name} has {len(episodes)} episodes, fewer than "
                    f"--episodes {args.episodes}"
                )
            results[name] = episodes[: args.episodes]
    lengths = {len(episodes) for episodes in results.values()}
    if len(lengths) > 1:
        sys.exit(
            f"error: the planners have {sorted(lengths)} episodes; pass --episodes N "
            "to compare the first N"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    summary = benchmark.summarise(results, task)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    comparisons = benchmark.comparisons(results)
    (args.out / "comparisons.json").write_text(json.dumps(comparisons, indent=2) + "\n")
    (args.out / "table.md").write_text(benchmark.format_table(summary, task))
    print(benchmark.format_table(summary, task), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
