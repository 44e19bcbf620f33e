"""The built-in synthetic dataset: DIGIT + side-webcam pushes of screws and balls.

``synthesize`` writes the canonical format (docs/data-format.md) that real recordings use, so one
loader reads both. Each trial draws its parameters from its own seed (dataset seed, trial index):
the output does not depend on the number of workers, and the motion not on the image size.
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ...progress import Progress
from ..format import FORMAT_VERSION, DataError
from ..pipeline import PAPER_SPLIT, split_counts, split_names
from . import physics, tactile, vision

GENERATOR = "vtjax-synth"
# 2: per-frame noise scaled to the output size. 3: the camera framed on each trial's interaction
# (framing "wide" draws and renders exactly version 2), the positive-control scenes. 4: the
# roll_out control's indentation is logarithmic in a_roll (physics.rest_indentation_mm); every
# other scene gives version 3's files.
GENERATOR_VERSION = 4
# Object mixes: the paper's subset (screws), balls only, and its full 250-trial set; then the two
# positive controls (docs/data-format.md section 5.3), scenes of their own.
OBJECT_MIXES = {
    "screw": {"screw": 1},
    "ball": {"ball_small": 1, "ball_medium": 1, "ball_large": 1},
    "mixed": {"screw": 100, "ball_small": 50, "ball_medium": 50, "ball_large": 50},
    "roll_out": {"ball_small": 1, "ball_medium": 1, "ball_large": 1},
    "approach": {"screw": 100, "ball_small": 50, "ball_medium": 50, "ball_large": 50},
}
DEFAULT_TRIALS = {"screw": 60, "ball": 150, "mixed": 250, "roll_out": 60, "approach": 60}
VARIANT_OF = {"roll_out": "roll_out", "approach": "approach"}  # mix -> scene; others "push"
X_PUSHES = (("x", 1), ("x", -1))  # the controls push across the image
ACTION_NAMES = ["x", "y", "z", "rx", "ry", "rz"]
STATE_COLUMNS = {  # column -> unit / meaning, recorded in dataset.json
    "finger_speed": "m/s, DIGIT speed along the push",
    "obj_x": "m, object centre",
    "obj_y": "m, object centre",
    "obj_z": "m, object centre",
    "obj_yaw": "rad, world yaw of the screw axis (balls: of the gel's u axis)",
    "obj_roll": "rad, rolling angle (ball, or rolling screw)",
    "contact": f"1 if the gel is indented by at least {physics.CONTACT_MM} mm",
    "indentation_mm": "mm, deepest indentation of the gel",
    "contact_u_mm": "mm, imprint centre across the gel (image columns), NaN without contact",
    "contact_v_mm": "mm, imprint centre up the gel (image rows upward), NaN without contact",
    "visible_frac": "fraction of the object's pixels not hidden by the finger, bracket or wrist",
    "box_y0": "fraction of the vision frame height: top of the contact-area box",
    "box_x0": "fraction of the vision frame width: left of the box",
    "box_y1": "fraction of the vision frame height: bottom of the box",
    "box_x1": "fraction of the vision frame width: right of the box",
}
PNG_FLAGS = [cv2.IMWRITE_PNG_COMPRESSION, 1]  # fast; the files stay byte-identical per seed


def trial_plan(objects: str, trials: int, seed: int) -> list[tuple[str, str, int]]:
    """(kind, axis, direction) per trial: the object mix in proportion, each kind cycling through
    the four push directions, then the trial order shuffled with the seed."""
    if objects not in OBJECT_MIXES:
        raise ValueError(f"objects must be one of {sorted(OBJECT_MIXES)}, not {objects!r}")
    mix = OBJECT_MIXES[objects]
    counts = split_counts(trials, list(mix.values()))
    directions = X_PUSHES if objects in VARIANT_OF else physics.DIRECTIONS
    plan = [
        (kind, *directions[i % len(directions)])
        for kind, count in zip(mix, counts, strict=True)
        for i in range(count)
    ]
    order = np.random.default_rng([seed, 1]).permutation(len(plan))
    return [plan[i] for i in order]


def merge(base: dict, overrides: dict) -> dict:
    """Nested dict ``base`` with ``overrides`` merged in (a new dict). An override dict whose
    base value is not a dict (absent, or None like a push without speed change) replaces it."""
    out = dict(base)
    for key, value in overrides.items():
        both = isinstance(value, dict) and isinstance(base.get(key), dict)
        out[key] = merge(base[key], value) if both else value
    return out


def trial_streams(seed: int, index: int) -> list[np.random.SeedSequence]:
    """The four random streams of trial ``index`` of dataset ``seed``: its parameters, its
    dynamics (`physics.simulate`'s jitter and drift, then the kinematics' encoder noise), the
    tactile and the vision renderer's noise."""
    return np.random.SeedSequence([seed, index]).spawn(4)


class NoNoise:
    """Stands in for a renderer's random generator: every normal draw is 0, so neither pixel
    noise nor the DIGIT's LED flicker is added (a frame's expectation over the noise)."""

    def standard_normal(self, size=None, dtype=np.float64):
        return np.zeros(() if size is None else size, dtype=dtype)


def contact_centre(params: dict, sim: dict, k: int) -> tuple[float, float]:
    """Imprint centre (u, v) in gel mm at frame k; NaN when not in contact.

    For a screw, the depth-weighted mean over the gel width of its (yawed) imprint.
    """
    if not sim["contact"][k]:
        return math.nan, math.nan
    obj, u0, alpha = params["object"], sim["u0"][k], sim["alpha"][k]
    v = physics.object_centre_v_mm(params)
    if obj["kind"] == "ball":
        return float(u0), v
    u = physics.U_SAMPLES
    rr = physics.screw_radius_profile(u, u0, alpha, obj)
    near = physics.near_extent_mm(obj, u0, alpha)
    depth = np.nan_to_num(rr - math.tan(alpha) * (u - u0) - (near - sim["pen"][k]), nan=0.0)
    depth = np.maximum(depth, 0.0)
    return float((u * depth).sum() / max(depth.sum(), 1e-9)), v


def tactile_height(params: dict, sim: dict, kin: dict, size: int, k: int) -> np.ndarray | None:
    """Imprint height map [size, size] (mm) at frame k, or None without indentation."""
    pen = sim["pen"][k]
    if pen <= 0:
        return None
    obj = params["object"]
    vc = physics.object_centre_v_mm(params)
    if obj["kind"] == "ball":
        rot = tactile.ball_rotation(obj, sim["roll"][k], kin["u"])
        axes = (kin["u"], np.array([0.0, 0.0, 1.0]), kin["n"])
        return tactile.ball_height(size, obj, sim["u0"][k], vc, pen, rot, axes)
    return tactile.screw_height(size, obj, sim["u0"][k], vc, pen, sim["alpha"][k], sim["roll"][k])


def simulate_trial(
    index: int,
    kind: str,
    axis: str,
    direction: int,
    seed: int = 0,
    frames: int = 40,
    fps: float = 20.0,
    overrides: dict | None = None,
    framing: str = "interaction",
    variant: str = "push",
) -> tuple[dict, dict, dict, tuple]:
    """Parameters, simulated state and kinematics of one trial, without rendering.

    Also returns the two random streams the tactile and vision renderers draw their noise from.
    Trial ``index`` of dataset ``seed`` always gets the same streams. ``framing`` and
    ``variant``: see `synth.physics.sample_params`.
    """
    streams = [np.random.default_rng(s) for s in trial_streams(seed, index)]
    params = physics.sample_params(
        streams[0], kind, axis, direction, frames, framing=framing, variant=variant, fps=fps
    )
    if overrides:
        params = merge(params, overrides)
    sim = physics.simulate(params, frames, fps, streams[1])
    kin = physics.kinematics(params, sim, streams[1])
    return params, sim, kin, (streams[2], streams[3])


def tactile_frame(background: np.ndarray, params, sim, kin, size: int, k: int, rng):
    """Tactile frame k `[size, size, 3]` uint8 over `tactile.background`; `rng` gives its LED
    flicker and noise (`NoNoise()`: neither)."""
    t_params = params["tactile"]
    height = tactile_height(params, sim, kin, size, k)
    return tactile.render(background, height, t_params["gain"], t_params["noise"], rng)


def vision_view(params: dict, size: int) -> tuple:
    """The per-trial part of the vision renderer: (camera, rays, light, static scene)."""
    camera = vision.make_camera(params["camera"], size)
    rays = camera.rays()
    light = vision.light_direction(params["camera"])
    return camera, rays, light, vision.static_scene(camera, rays, params, light)


def vision_frame(view: tuple, params: dict, kin: dict, k: int, rng) -> tuple[np.ndarray, float]:
    """Vision frame k `[S, S, 3]` uint8 of a `vision_view` and the visible fraction of the
    object; `rng` gives the pixel noise (`NoNoise()`: none)."""
    camera, rays, light, static = view
    prims = vision.scene_prims(params, kin, k)
    color, visible = vision.render_frame(camera, rays, static, prims, params, kin, k, light)
    return vision.finish(color, camera, params["camera"], rng), visible


def render_trial(params: dict, sim: dict, kin: dict, size: int, rngs=None) -> dict:
    """Every frame of a simulated trial: vision and tactile `[T, size, size, 3]` uint8,
    tactile_ref `[size, size, 3]` uint8 and visible `[T]` (the object's unhidden share).
    ``rngs``: the tactile and vision noise streams (`simulate_trial`'s); None
    renders noise-free (no pixel noise, no LED flicker)."""
    t_rng, v_rng = (NoNoise(), NoNoise()) if rngs is None else rngs
    frames = len(sim["pen"])
    bg = tactile.background(size, params["tactile"])
    ref = tactile.render(bg, None, params["tactile"]["gain"], params["tactile"]["noise"], t_rng)
    touch = np.stack([tactile_frame(bg, params, sim, kin, size, k, t_rng) for k in range(frames)])
    view = vision_view(params, size)
    images, visible = [], []
    for k in range(frames):
        image, vis = vision_frame(view, params, kin, k, v_rng)
        images.append(image)
        visible.append(vis)
    return {
        "vision": np.stack(images),
        "tactile": touch,
        "tactile_ref": ref,
        "visible": np.array(visible),
    }


def generate_trial(
    index: int,
    kind: str,
    axis: str,
    direction: int,
    seed: int = 0,
    size: int = 64,
    frames: int = 40,
    fps: float = 20.0,
    overrides: dict | None = None,
    framing: str = "interaction",
    variant: str = "push",
) -> dict:
    """Render one trial in memory.

    Returns vision, tactile [T, size, size, 3] uint8 RGB, tactile_ref [size, size, 3] uint8,
    actions [T, 6] float64, t [T] float64, state (column -> [T] float64), params (every sampled
    parameter), sim and kin (the simulated state, for tests). ``overrides`` is merged over the
    sampled parameters (tests pin nuisance factors with it). ``framing`` and ``variant``: see
    `synth.physics.sample_params`.
    """
    params, sim, kin, rngs = simulate_trial(
        index, kind, axis, direction, seed, frames, fps, overrides, framing, variant
    )
    rendered = render_trial(params, sim, kin, size, rngs)
    camera = vision.make_camera(params["camera"], size)
    framed = framing == "interaction"
    boxes = np.array([vision.contact_box(camera, params, kin, k, framed) for k in range(frames)])
    centres = np.array([contact_centre(params, sim, k) for k in range(frames)])
    state = {
        "finger_speed": sim["v_f"],
        "obj_x": kin["centre"][:, 0],
        "obj_y": kin["centre"][:, 1],
        "obj_z": kin["centre"][:, 2],
        "obj_yaw": kin["obj_yaw"],
        "obj_roll": sim["roll"],
        "contact": sim["contact"].astype(np.float64),
        "indentation_mm": sim["pen"],
        "contact_u_mm": centres[:, 0],
        "contact_v_mm": centres[:, 1],
        "visible_frac": rendered["visible"],
        **{name: boxes[:, i] for i, name in enumerate(("box_y0", "box_x0", "box_y1", "box_x1"))},
    }
    return {
        "vision": rendered["vision"],
        "tactile": rendered["tactile"],
        "tactile_ref": rendered["tactile_ref"],
        "actions": kin["actions"],
        "t": np.arange(frames) / fps,
        "state": state,
        "params": params,
        "sim": sim,
        "kin": kin,
    }


def write_json(path: Path, value) -> None:
    path.write_text(json.dumps(value, indent=2, sort_keys=True) + "\n", encoding="utf-8")


def write_png(path: Path, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), PNG_FLAGS):
        raise OSError(f"could not write {path}")


def write_trial(folder: Path, trial: dict, meta: dict) -> None:
    """Write one generated trial in the canonical folder layout."""
    for sub in ("vision", "tactile"):
        if (folder / sub).exists():
            shutil.rmtree(folder / sub)  # an identical earlier run: start the trial afresh
        (folder / sub).mkdir(parents=True)
    for k, (v, t) in enumerate(zip(trial["vision"], trial["tactile"], strict=True)):
        write_png(folder / "vision" / f"{k:06d}.png", v)
        write_png(folder / "tactile" / f"{k:06d}.png", t)
    write_png(folder / "tactile_ref.png", trial["tactile_ref"])
    lines = ["frame,t," + ",".join(ACTION_NAMES)]
    for k, (t, row) in enumerate(zip(trial["t"], trial["actions"], strict=True)):
        lines.append(f"{k},{t:.4f}," + ",".join(f"{a:.7f}" for a in row))
    (folder / "actions.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    names = list(trial["state"])
    lines = ["frame,t," + ",".join(names)]
    for k, t in enumerate(trial["t"]):
        lines.append(f"{k},{t:.4f}," + ",".join(f"{trial['state'][n][k]:.6g}" for n in names))
    (folder / "state.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    write_json(folder / "meta.json", meta)


def _render_and_write(job: tuple) -> str:
    """Worker task: generate trial ``index`` and write it. Returns the trial name."""
    out, name, index, kind, axis, direction, config, split = job
    trial = generate_trial(
        index,
        kind,
        axis,
        direction,
        config["seed"],
        config["size"],
        config["frames"],
        config["fps"],
        framing=config["framing"],
        variant=VARIANT_OF.get(config["objects"], "push"),
    )
    obj = trial["params"]["object"]
    meta = {
        "trial_id": name,
        "index": index,
        "object": obj["kind"],
        "object_subtype": obj.get("size", obj.get("finish")),
        "motion_axis": axis,
        "direction": direction,
        "split": split,
        "params": trial["params"],
    }
    write_trial(Path(out) / name, trial, meta)
    return name


def _init_worker() -> None:
    cv2.setNumThreads(1)  # the workers already use every core


def dataset_meta(config: dict) -> dict:
    """dataset.json of a synthetic dataset; ``generator`` identifies an identical earlier run."""
    size = config["size"]
    return {
        "format_version": FORMAT_VERSION,
        "name": f"vtjax synthetic ({config['objects']})",
        "fps": config["fps"],
        "n_frames": config["frames"],
        "action_names": ACTION_NAMES,
        "action_units": ["m", "m", "m", "rad", "rad", "rad"],
        "rotation_repr": "rotvec",
        "action_frame": "robot_base",
        "action_kind": "measured_tcp_pose",
        "vision": {
            "source_resolution": [size, size],
            "color_order": "RGB",
            "camera": (
                "side webcam, 640x480 optics squashed to a square, looking along +y, "
                + (
                    "framed on each trial's interaction"
                    if config["framing"] == "interaction"
                    else "a fixed wide view of the workspace"
                )
            ),
        },
        "tactile": {
            "sensor": "DIGIT (synthetic)",
            "source_resolution": [size, size],
            "transpose": False,
            "color_order": "RGB",
        },
        "target_resolution": [size, size],
        "state_columns": STATE_COLUMNS,
        "generator": {"name": GENERATOR, "version": GENERATOR_VERSION, **config},
    }


def check_target(out: Path, meta: dict) -> None:
    """Refuse to write into a non-empty folder unless it is an identical earlier synth output."""
    if not out.exists() or not any(out.iterdir()):
        return
    try:
        previous = json.loads((out / "dataset.json").read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError):
        previous = None
    if not isinstance(previous, dict) or previous.get("generator") != meta["generator"]:
        raise DataError(
            f"{out} is not empty and is not an earlier synth output with the same settings. "
            "Fix: choose a new or empty --out folder (existing data is never overwritten)."
        )


def synthesize(
    out_dir: str | Path,
    trials: int | None = None,
    objects: str = "screw",
    size: int = 64,
    seed: int = 0,
    frames: int = 40,
    fps: float = 20.0,
    split=PAPER_SPLIT,
    workers: int = 1,
    progress: bool = True,
    framing: str = "interaction",
) -> Path:
    """Write a synthetic dataset (dataset.json, splits.json, trial_NNN/ folders) to out_dir.

    trials defaults to 60 for "screw" (the paper's subset), 150 for "ball" and 250 for "mixed"
    (100 screws and 50 balls of each of three sizes), 60 for the controls "roll_out" and
    "approach". framing: "interaction" (the camera framed on each trial's push) or "wide"
    (generator version 2's fixed view). Same arguments -> byte-identical files.
    """
    if objects not in OBJECT_MIXES:
        raise ValueError(f"objects must be one of {sorted(OBJECT_MIXES)}, not {objects!r}")
    if framing not in physics.FRAMINGS:
        raise ValueError(f"framing must be one of {physics.FRAMINGS}, not {framing!r}")
    trials = DEFAULT_TRIALS[objects] if trials is None else int(trials)
    if trials < 1 or size < 8 or frames < 2:
        raise ValueError("need trials >= 1, size >= 8 and frames >= 2")
    out = Path(out_dir)
    config = {
        "objects": objects,
        "trials": trials,
        "size": int(size),
        "seed": int(seed),
        "frames": int(frames),
        "fps": float(fps),
        "split": [float(s) for s in split],
        "framing": framing,
    }
    meta = dataset_meta(config)
    check_target(out, meta)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "dataset.json", meta)
    plan = trial_plan(objects, trials, seed)
    names = [f"trial_{i:03d}" for i in range(trials)]
    splits = split_names(names, split, seed)
    write_json(out / "splits.json", splits)
    split_of = {n: key for key, members in splits.items() for n in members}
    jobs = [(str(out), name, i, *plan[i], config, split_of[name]) for i, name in enumerate(names)]
    bar = Progress(trials, "synth", unit="trials") if progress else None
    if bar is not None:
        bar.update(0)
    if workers <= 1:
        results = map(_render_and_write, jobs)
        pool = None
    else:
        # spawn: safe even when the caller has already started JAX's threads.
        pool = multiprocessing.get_context("spawn").Pool(workers, initializer=_init_worker)
        results = pool.imap_unordered(_render_and_write, jobs)
    try:
        for done, _ in enumerate(results, start=1):
            if bar is not None:
                bar.update(done, force=done == trials)
    except BaseException:
        if pool is not None:
            pool.terminate()  # e.g. Ctrl-C: do not wait for the queued trials
        raise
    finally:
        if pool is not None:
            pool.close()
            pool.join()
        if bar is not None:
            bar.close()
    return out


def ensure_synthetic(
    cache_dir: str | Path,
    objects: str = "screw",
    trials: int | None = None,
    size: int = 64,
    seed: int = 0,
    frames: int = 40,
    fps: float = 20.0,
    workers: int = 1,
    progress: bool = True,
    framing: str = "interaction",
) -> Path:
    """Path of a cached synthetic dataset with these settings, generating it on first use.

    Generation goes to a temporary folder renamed at the end, so an interrupted run never leaves
    a half-written dataset that later calls would take for complete.
    """
    trials = DEFAULT_TRIALS[objects] if trials is None else int(trials)
    settings = f"{objects}-{framing}-{trials}t-{size}px-{frames}f-{fps:g}fps-seed{seed}"
    name = f"synth-v{GENERATOR_VERSION}-{settings}"
    path = Path(cache_dir) / name
    if path.is_dir():
        return path
    tmp = Path(cache_dir) / f".{name}.tmp{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    synthesize(
        tmp, trials, objects, size, seed, frames, fps, PAPER_SPLIT, workers, progress, framing
    )
    try:
        tmp.rename(path)
    except OSError:  # another process finished the same dataset first
        shutil.rmtree(tmp)
    return path
