"""The push benchmark (docs/control.md, "Benchmark"): every planner gets the same seeded
episodes (start scene and goal), pushes for a fixed number of frames, and is scored by the
designated point's final distance to its goal and the success rate within a tolerance, each
with a 95 % bootstrap interval over episodes (`vtjax.eval.stats.interval`).

Writes to the output folder: summary.json ({planner: {"goal_distance_mm", "success_rate":
{"mean", "low", "high"}, "episodes"}}), comparisons.json (paired differences of the final
distance between planners on the same episodes, `vtjax.eval.stats.improvement`), episodes.json
(every episode's distance over time), run.json (the settings and the planning times),
table.md, distance.png (goal distance over time) and episode GIFs.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import pathlib
import time

import numpy as np

from vtjax.control import planners as planners_lib
from vtjax.control import world as world_lib
from vtjax.errors import VtjaxError
from vtjax.eval import reports, stats
from vtjax.progress import Progress


class GoalError(VtjaxError, ValueError):
    """A goal the episode cannot have (outside the workspace)."""


@dataclasses.dataclass(frozen=True)
class Task:
    """The episodes of a benchmark: the world (object mix, image size, framing), the episode
    length in frames, where goals lie (`goal_mm` fixed, else drawn from `goal_range_mm` along
    the push from the object's start), the success tolerance and the seed."""

    objects: str = "roll_out"
    size: int = 32
    framing: str = "interaction"
    steps: int = 20
    goal_range_mm: tuple[float, float] = (15.0, 50.0)
    goal_mm: float | None = None
    tolerance_mm: float = 10.0
    seed: int = 0

    def world(self) -> world_lib.PushWorld:
        # 40 frames: the generator's trial length, which its camera framing is planned for.
        return world_lib.PushWorld(self.objects, self.size, 40, framing=self.framing)


def make_goal(world: world_lib.PushWorld, task: Task, index: int) -> planners_lib.Goal:
    """Episode `index`'s goal, after `world.reset`: `task.goal_mm` along the push from the
    object's start, or a distance drawn uniformly from `task.goal_range_mm` (its top cut to
    the room the workspace leaves) with its own seed."""
    if task.goal_mm is not None:
        distance = float(task.goal_mm)
    else:
        lo, hi = task.goal_range_mm
        hi = max(lo, min(hi, world.goal_room_mm() - 1.0))
        distance = float(np.random.default_rng([task.seed, index, 0x60A1]).uniform(lo, hi))
    try:
        point = world.goal_point(distance)
    except ValueError as err:
        raise GoalError(f"episode {index}: {err}") from None
    return planners_lib.Goal(point, world.pixel(point), world.goal_image(point), distance)


def distances(world: world_lib.PushWorld, goal: planners_lib.Goal) -> tuple[float, float]:
    """The designated point's distance to the goal now: in the plane (mm) and in the image
    (pixels)."""
    centre = world.object_centre()
    mm = 1000.0 * float(np.hypot(*(centre[:2] - goal.point[:2])))
    pixel = world.pixel(centre)
    return mm, float(np.hypot(*(pixel - goal.pixel)))


def run_episode(world, planner, task: Task, index: int, keep_frames: bool = False) -> dict:
    """One episode: `task.steps` frames of acting and observing. Returns the distances over time
    ([steps + 1] each, frame 0 first), the goal, how many commands were clipped, the seconds per
    planning step, and with `keep_frames` the real frames and the plans' previews."""
    observation = world.reset(task.seed, index)
    goal = make_goal(world, task, index)
    planner.begin(world, goal, index, observation)
    d_mm, d_px = distances(world, goal)
    mm, px = [d_mm], [d_px]
    frames, previews, clipped, seconds = [observation.vision], [], 0, 0.0
    for _ in range(task.steps):
        start = time.perf_counter()
        displacement, preview = planner.act(world, observation)
        seconds += time.perf_counter() - start
        observation, _, clip = world.step(displacement)
        clipped += bool(clip.clipped)
        d_mm, d_px = distances(world, goal)
        mm.append(d_mm)
        px.append(d_px)
        if keep_frames:
            frames.append(observation.vision)
            previews.append(preview)
    out = {
        "index": index,
        "object": world.params["object"]["kind"],
        "goal_mm": goal.distance_mm,
        "distance_mm": mm,
        "distance_px": px,
        "clipped_steps": clipped,
        "seconds_per_step": seconds / task.steps,
    }
    if keep_frames:
        out.update(frames=frames, previews=previews, goal=goal)
    return out


def interval_dict(values) -> dict:
    found = stats.interval(np.asarray(values, dtype=np.float64))
    return {"mean": found.mean, "low": found.low, "high": found.high}


def summarise(results: dict[str, list[dict]], task: Task) -> dict:
    """summary.json: per planner the final goal distance (mm and pixels) and the success rate
    (final distance <= `task.tolerance_mm`) with their 95 % intervals over episodes."""
    summary = {}
    for name, episodes in results.items():
        final_mm = [e["distance_mm"][-1] for e in episodes]
        final_px = [e["distance_px"][-1] for e in episodes]
        success = [float(d <= task.tolerance_mm) for d in final_mm]
        summary[name] = {
            "goal_distance_mm": interval_dict(final_mm),
            "goal_distance_px": interval_dict(final_px),
            "success_rate": interval_dict(success),
            "episodes": len(episodes),
        }
    return summary


def comparisons(results: dict[str, list[dict]]) -> dict:
    """Paired differences of the final distance (mm) on the same episodes, for every pair:
    "A vs B" = mean(B) - mean(A) with its interval (positive: A ends closer), and A's distance
    as a fraction of B's."""
    out = {}
    for a, b in itertools.permutations(results, 2):
        final_a = np.array([e["distance_mm"][-1] for e in results[a]])
        final_b = np.array([e["distance_mm"][-1] for e in results[b]])
        difference = stats.improvement(final_a, final_b)
        out[f"{a} vs {b}"] = {
            "difference_mm": {
                "mean": difference.mean,
                "low": difference.low,
                "high": difference.high,
            },
            "ratio": float(final_a.mean() / max(final_b.mean(), 1e-12)),
        }
    return out


def format_table(summary: dict, task: Task) -> str:
    """table.md: one row per planner."""
    lines = [
        f"| planner | final goal distance, mm | pixels | success (<= {task.tolerance_mm:g} mm) "
        "| episodes |",
        "| --- | --- | --- | --- | --- |",
    ]

    def cell(v, digits=1, scale=1.0):
        return (
            f"{scale * v['mean']:.{digits}f} [{scale * v['low']:.{digits}f}, "
            f"{scale * v['high']:.{digits}f}]"
        )

    for name, row in summary.items():
        lines.append(
            f"| {name} | {cell(row['goal_distance_mm'])} | {cell(row['goal_distance_px'], 2)} | "
            f"{cell(row['success_rate'], 0, 100.0)} % | {row['episodes']} |"
        )
    return "\n".join(lines) + "\n"


def plot_distance(path: pathlib.Path, results: dict[str, list[dict]], task: Task) -> None:
    """Goal distance (mm) over the frames of an episode: per planner the mean over episodes
    with its 95 % interval, and the success tolerance (matplotlib, as `vtjax.eval.reports`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    frames = np.arange(task.steps + 1)
    for name, episodes in results.items():
        values = np.array([e["distance_mm"] for e in episodes])  # [E, T]
        bands = [stats.interval(values[:, t]) for t in frames]
        ax.plot(frames, values.mean(axis=0), label=name)
        ax.fill_between(frames, [b.low for b in bands], [b.high for b in bands], alpha=0.2)
    ax.axhline(task.tolerance_mm, color="k", linestyle=":", label="tolerance")
    ax.set_xlabel("frame")
    ax.set_ylabel("goal distance, mm")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"{task.objects}, {task.size} px: mean over {len(episodes)} episodes, 95 % CI")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def episode_frames(episode: dict) -> list[np.ndarray]:
    """GIF frames of an episode: the real frame with the goal pixel marked | the plan's
    prediction of that frame (made one frame before) | the plan's last predicted frame | the
    goal image; panels the planner has no prediction for stay black."""
    import cv2

    goal = episode["goal"]
    names = ["real", "predicted", "plan end", "goal"]
    blank = np.zeros_like(episode["frames"][0], dtype=np.float32)
    out = []
    for t, frame in enumerate(episode["frames"]):
        real = frame.astype(np.float32) / 255.0
        preview = episode["previews"][t - 1] if t > 0 else None
        guess = preview["predictions"][0] if preview else blank
        end = preview["predictions"][-1] if preview else blank
        tiles = [reports.to_uint8(p) for p in (real, guess, end, goal.image / 255.0)]
        scale = tiles[0].shape[0] / real.shape[0]
        r, c = ((goal.pixel + 0.5) * scale).round().astype(int)
        cv2.drawMarker(tiles[0], (int(c), int(r)), (255, 0, 0), cv2.MARKER_CROSS, 9, 1)
        labels = [f"{names[0]} {t} {episode['distance_mm'][t]:.0f}mm", *names[1:]]
        out.append(reports.labelled_row(tiles, labels))
    return out


def benchmark(planners: dict, task: Task, episodes: int, gifs: int = 2, progress: bool = True):
    """Runs every planner on episodes 0..`episodes`-1 of `task`. Returns (results per planner,
    the GIF episodes per planner)."""
    world = task.world()
    results = {name: [] for name in planners}
    shown = {name: [] for name in planners}
    bar = Progress(episodes * len(planners), "control", unit="episodes") if progress else None
    done = 0
    for name, planner in planners.items():
        for index in range(episodes):
            episode = run_episode(world, planner, task, index, keep_frames=index < gifs)
            if index < gifs:
                shown[name].append(episode)
                episode = {
                    k: v for k, v in episode.items() if k not in ("frames", "previews", "goal")
                }
            results[name].append(episode)
            done += 1
            if bar is not None:
                bar.update(
                    done, force=done == episodes * len(planners), mm=episode["distance_mm"][-1]
                )
    if bar is not None:
        bar.close()
    return results, shown


def write_outputs(out: pathlib.Path, results: dict, shown: dict, task: Task, run: dict) -> dict:
    """Every output file into `out` (a staging folder, `vtjax.run.rundir.replacing`); returns the
    summary."""
    summary = summarise(results, task)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    (out / "comparisons.json").write_text(json.dumps(comparisons(results), indent=2) + "\n")
    (out / "episodes.json").write_text(json.dumps(results, indent=1) + "\n")
    timing = {
        name: float(np.mean([e["seconds_per_step"] for e in eps])) for name, eps in results.items()
    }
    run = {**run, "task": dataclasses.asdict(task), "seconds_per_step": timing}
    (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
    (out / "table.md").write_text(format_table(summary, task))
    plot_distance(out / "distance.png", results, task)
    for name, episodes in shown.items():
        for episode in episodes:
            reports.write_gif(
                out / f"{name}_episode{episode['index']}.gif", episode_frames(episode)
            )
    return summary
