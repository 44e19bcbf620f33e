"""Reading and validating recorded trials in the canonical on-disk format (docs/data-format.md).

One set of checks serves both the command-line validator and the training loader, so a dataset that
validates is exactly a dataset that loads. Every defect becomes a :class:`Problem` naming the trial,
the file (with CSV line and column where it applies), what is wrong and what to do about it; data
defects never surface as Python tracebacks.
"""

from __future__ import annotations

import csv
import json
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vtjax.errors import VtjaxError

FORMAT_VERSION = 1
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
# Files with a frame number but another image type: reported instead of silently ignored.
OTHER_IMAGE_SUFFIXES = (".bmp", ".tif", ".tiff", ".webp", ".gif")
BOX_COLUMNS = ("box_y0", "box_x0", "box_y1", "box_x1")
# Consecutive timestamps may deviate this much (as a fraction of 1/fps) from the nominal step.
FPS_TOLERANCE = 0.5
# At most this many messages of one kind per file, so a broken file does not flood the report.
MAX_REPEATS = 3
# Actions load as float32: a value beyond its range would become inf.
FLOAT32_MAX = float(np.finfo(np.float32).max)


class DataError(VtjaxError):
    """A dataset defect, with a message that names the trial, the file and the fix."""


@dataclass(frozen=True)
class Problem:
    """One defect. ``where`` is e.g. ``"actions.csv line 14 (frame 12), column 'y'"``."""

    trial: str
    where: str
    what: str
    fix: str

    def __str__(self) -> str:
        return f"{self.trial}: {self.where}: {self.what}. Fix: {self.fix}."


@dataclass
class Trial:
    """One decoded trial; all arrays share the frame count T.

    vision, tactile: [T, H, W, 3] uint8 RGB. tactile_ref: [H, W, 3] uint8 (no-contact frame).
    actions: [T, A] float32. t: [T] float64 seconds. state: column -> [T] float64, or None.
    contact_box: [T, 4] float32 (y0, x0, y1, x1) as fractions of the vision frame, or None.
    source_size: modality -> (H, W) as stored on disk, before resizing.
    """

    name: str
    vision: np.ndarray
    tactile: np.ndarray
    tactile_ref: np.ndarray
    actions: np.ndarray
    t: np.ndarray
    meta: dict
    state: dict | None = None
    contact_box: np.ndarray | None = None
    path: Path | None = None
    source_size: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.actions.shape[0])


@dataclass
class Dataset:
    """Decoded trials of one dataset root. ``skipped`` maps defective trial names to the reason."""

    root: Path
    meta: dict
    trials: dict[str, Trial]
    action_names: list[str]
    skipped: dict[str, str] = field(default_factory=dict)

    @property
    def names(self) -> list[str]:
        return sorted(self.trials, key=natural_key)


def natural_key(name: str) -> list:
    """Sort key that orders ``trial_2`` before ``trial_10`` (numbers compare as numbers)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _where_json(path: Path, err: json.JSONDecodeError) -> str:
    return f"{path.name} line {err.lineno} column {err.colno}"


def read_json(path: Path, trial: str) -> tuple[dict | None, list[Problem]]:
    """Parse a JSON object file; a parse error becomes a Problem with the line and column."""
    try:
        text = path.read_text(encoding="utf-8-sig")  # tolerate a BOM (Windows editors)
    except (OSError, UnicodeDecodeError) as err:
        return None, [Problem(trial, path.name, f"cannot be read ({err})", "re-create the file")]
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        where = _where_json(path, err)
        return None, [Problem(trial, where, f"is not valid JSON ({err.msg})", "repair the syntax")]
    if not isinstance(value, dict):
        what = f"holds a JSON {type(value).__name__}, not an object"
        return None, [Problem(trial, path.name, what, 'write an object such as {"fps": 20}')]
    return value, []


def check_dataset_meta(
    meta: dict, trial: str = "dataset", file: str = "dataset.json"
) -> list[Problem]:
    """Check the keys the loader relies on (fps, action_names, colour order, n_frames).

    ``file`` names where the keys came from: dataset.json, or a trial's meta.json merged over it.
    """
    problems = []

    def bad(key: str, what: str, fix: str) -> None:
        problems.append(Problem(trial, f"{file} key '{key}'", what, fix))

    fps = meta.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not fps > 0:
        bad("fps", f"is {fps!r}, not a positive number", 'add e.g. "fps": 20')
    names = meta.get("action_names")
    valid_names = (
        isinstance(names, list)
        and names
        and all(isinstance(n, str) and n for n in names)
        and len(set(names)) == len(names)
    )
    if not valid_names:
        bad("action_names", f"is {names!r}", 'list unique column names, e.g. ["x","y","z"]')
    elif {"frame", "t"} & set(names):
        bad("action_names", "contains 'frame' or 't'", "list only the action columns")
    units = meta.get("action_units")
    if units is not None and (not isinstance(units, list) or len(units) != len(names or [])):
        bad("action_units", "does not match action_names in length", "give one unit per action")
    for modality in ("vision", "tactile"):
        order = (meta.get(modality) or {}).get("color_order", "RGB")
        if order not in ("RGB", "BGR"):
            bad(f"{modality}.color_order", f"is {order!r}", 'use "RGB" or "BGR"')
    n_frames = meta.get("n_frames")
    if n_frames is not None and (not isinstance(n_frames, int) or n_frames < 1):
        bad("n_frames", f"is {n_frames!r}", "give a positive integer or remove the key")
    return problems


def read_dataset_meta(root: Path) -> tuple[dict | None, list[Problem]]:
    """Read and check ``root/dataset.json``."""
    path = root / "dataset.json"
    if not path.is_file():
        what = "is missing"
        fix = 'create it with at least {"fps": 20, "action_names": ["x","y","z","rx","ry","rz"]}'
        return None, [Problem("dataset", "dataset.json", what, fix)]
    meta, problems = read_json(path, "dataset")
    if meta is None:
        return None, problems
    problems = check_dataset_meta(meta)
    return (meta if not problems else None), problems


def find_trials(root: Path) -> tuple[dict[str, Path], list[Problem]]:
    """Trial name -> folder or ``.npz`` file. A folder is a trial if it holds any trial file."""
    markers = ("actions.csv", "vision", "tactile", "meta.json")
    found: dict[str, Path] = {}
    problems = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith("."):
            continue
        is_folder = entry.is_dir() and any((entry / m).exists() for m in markers)
        is_npz = entry.is_file() and entry.suffix == ".npz"
        if not (is_folder or is_npz):
            continue
        name = entry.name if is_folder else entry.stem
        if name in found:
            what = f"is stored twice ({found[name].name} and {entry.name})"
            problems.append(Problem(name, entry.name, what, "keep only one of them"))
            continue
        found[name] = entry
    return {name: found[name] for name in sorted(found, key=natural_key)}, problems


def list_frames(folder: Path, trial: str) -> tuple[list[Path], list[Problem]]:
    """Frame files of one modality folder, ordered by their frame number (not lexically)."""
    rel = folder.name
    if not folder.is_dir():
        return [], [Problem(trial, f"{rel}/", "folder is missing", f"add {rel}/000000.png, ...")]
    numbered: dict[int, Path] = {}
    problems = []
    for path in folder.iterdir():
        if path.name.startswith(".") or not path.is_file():
            continue
        suffix = path.suffix.lower()
        digits = re.findall(r"\d+", path.stem)
        if suffix in OTHER_IMAGE_SUFFIXES and digits:
            fix = "convert it to PNG"
            problems.append(Problem(trial, f"{rel}/{path.name}", "unsupported image type", fix))
            continue
        if suffix not in IMAGE_SUFFIXES:
            continue
        if not digits:
            what = "has no frame number in its name"
            fix = "name frames 000000.png, 000001.png, ..."
            problems.append(Problem(trial, f"{rel}/{path.name}", what, fix))
            continue
        index = int(digits[-1])
        if index in numbered:
            what = f"has the same frame number {index} as {numbered[index].name}"
            problems.append(Problem(trial, f"{rel}/{path.name}", what, "remove one of the two"))
            continue
        numbered[index] = path
    if not numbered and not problems:
        problems.append(Problem(trial, f"{rel}/", "holds no frames", "add 000000.png, ..."))
    indices = sorted(numbered)
    missing = sorted(set(range(indices[-1] + 1)) - set(indices)) if indices else []
    for index in missing[:MAX_REPEATS]:
        expected = frame_file_name(numbered[indices[0]].name, index)
        what = f"is missing: frames are numbered contiguously from 0 ({len(indices)} files found)"
        fix = "restore the missing frame or renumber the frames"
        problems.append(Problem(trial, f"{rel}/{expected}", what, fix))
    return [numbered[i] for i in indices], problems


def frame_file_name(sibling: str, index: int) -> str:
    """The file name frame ``index`` would have, following a sibling's pattern and padding."""
    match = list(re.finditer(r"\d+", Path(sibling).stem))[-1]
    digits = f"{index:0{len(match.group())}d}"
    return sibling[: match.start()] + digits + sibling[match.end() :]


def decode_image(path: Path) -> np.ndarray | None:
    """Decode an image file to [H, W, C] as stored (BGR for colour), or None if it is not one."""
    data = np.fromfile(path, dtype=np.uint8)
    if data.size == 0:
        return None
    # A corrupt file is reported by the validator; OpenCV's own log lines would only add noise.
    level = cv2.utils.logging.getLogLevel()
    cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    try:
        return cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    finally:
        cv2.utils.logging.setLogLevel(level)


def resize_frames(frames: np.ndarray, size: int | None) -> np.ndarray:
    """[T, H, W, 3] uint8 -> [T, size, size, 3] with area interpolation (a plain squash)."""
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    return np.stack([cv2.resize(f, (size, size), interpolation=cv2.INTER_AREA) for f in frames])


def check_image(img: np.ndarray | None, trial: str, rel: str) -> Problem | None:
    """A decoded frame must be an 8-bit, 3-channel image."""
    if img is None:
        what = "cannot be decoded (corrupt or not an image)"
        return Problem(trial, rel, what, "re-export the frame from the recording")
    if img.ndim != 3 or img.shape[2] != 3:
        channels = 1 if img.ndim == 2 else img.shape[2]
        return Problem(trial, rel, f"has {channels} channel(s), 3 needed", "save it as RGB")
    if img.dtype != np.uint8:
        return Problem(trial, rel, f"is {img.dtype}, 8-bit needed", "save it as 8-bit RGB")
    return None


def read_modality(
    frames: list[Path], trial: str, size: int | None
) -> tuple[np.ndarray | None, tuple | None, list[Problem]]:
    """Decode one modality's frames; all must decode to one size. Returns [T, H, W, 3] RGB."""
    decoded, problems, first = [], [], None
    for path in frames:
        rel = f"{path.parent.name}/{path.name}"
        img = decode_image(path)
        problem = check_image(img, trial, rel)
        if problem is None and first is not None and img.shape != first[1].shape:
            h, w = img.shape[:2]
            fh, fw = first[1].shape[:2]
            what = f"is {h}x{w} but {first[0]} is {fh}x{fw}"
            problem = Problem(trial, rel, what, "give all frames of one modality the same size")
        if problem is not None:
            problems.append(problem)
            continue
        if first is None:
            first = (rel, img)
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        decoded.append(resize_frames(rgb[None], size)[0])
    if problems or not decoded:
        return None, None, problems
    return np.stack(decoded), first[1].shape[:2], []


def parse_csv(path: Path, trial: str) -> tuple[list[str], list[list[float]], list[Problem]]:
    """Parse a numeric CSV with a header row. Cells parse as float ('nan' is kept as NaN)."""
    rel = path.name
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        return [], [], [Problem(trial, rel, f"cannot be read ({err})", "re-create the file")]
    if not rows:
        return [], [], [Problem(trial, rel, "is empty", "write a header row and one row per frame")]
    header = [h.strip() for h in rows[0]]
    values, problems = [], []
    for line, row in enumerate(rows[1:], start=2):
        if len(problems) >= MAX_REPEATS:
            break
        where = f"{rel} line {line} (frame {line - 2})"
        if len(row) != len(header):
            what = f"has {len(row)} values but the header has {len(header)} columns"
            fix = f"write exactly {len(header)} comma-separated values ({','.join(header)})"
            problems.append(Problem(trial, where, what, fix))
            continue
        parsed = []
        for name, cell in zip(header, row, strict=True):
            try:
                parsed.append(float(cell))
            except ValueError:
                what = f"value {cell.strip()!r} is not a number"
                problems.append(Problem(trial, f"{where}, column '{name}'", what, "write a number"))
                break
        else:
            values.append(parsed)
    return header, values, problems


def finite_float32(values: np.ndarray) -> np.ndarray:
    """True where a value is a finite float32 number: not NaN or infinite, and |x| within
    float32's range (a larger float64 would turn into inf when the actions are loaded)."""
    return np.isfinite(values) & (np.abs(values) <= FLOAT32_MAX)


def check_actions(
    header: list[str], rows: list[list[float]], names: list[str], fps: float, trial: str
) -> tuple[np.ndarray | None, np.ndarray | None, list[Problem]]:
    """Check actions.csv content: columns, frame numbers, finite values, timestamps vs fps."""
    rel = "actions.csv"
    required = ["frame", "t", *names]
    missing = [c for c in required if c not in header]
    unknown = [c for c in header if c not in required]
    problems = []
    if missing or unknown:
        what = f"header is {','.join(header)}"
        fix = f"use the columns {','.join(required)} (declare extra actions in dataset.json)"
        return None, None, [Problem(trial, f"{rel} header", what, fix)]
    table = np.asarray(rows, dtype=np.float64).reshape(len(rows), len(header))
    col = {name: table[:, header.index(name)] for name in required}

    def at(row: int, name: str) -> str:
        return f"{rel} line {row + 2} (frame {row}), column '{name}'"

    for name in required:
        bad = np.flatnonzero(~finite_float32(col[name]))[:MAX_REPEATS]
        for row in bad:
            value = col[name][row]
            what = f"value is {value}" + (
                f", beyond float32's range (|x| <= {FLOAT32_MAX:.4g}): it would load as inf"
                if np.isfinite(value)
                else ""
            )
            fix = f"write a finite number within +-{FLOAT32_MAX:.4g} (values load as float32)"
            problems.append(Problem(trial, at(row, name), what, fix))
    if problems:
        return None, None, problems
    wrong = np.flatnonzero(col["frame"] != np.arange(len(rows)))[:1]
    for row in wrong:
        what = f"frame number is {col['frame'][row]:g}, expected {row}"
        fix = "number the rows 0, 1, 2, ... in frame order"
        problems.append(Problem(trial, at(row, "frame"), what, fix))
    t = col["t"]
    dt = np.diff(t)
    for row in np.flatnonzero(dt <= 0)[:MAX_REPEATS] + 1:
        what = f"t = {t[row]:.6g} s does not increase (previous {t[row - 1]:.6g} s)"
        problems.append(Problem(trial, at(row, "t"), what, "timestamps must strictly increase"))
    step = 1.0 / fps
    off = np.flatnonzero((dt > 0) & (np.abs(dt - step) > FPS_TOLERANCE * step))[:MAX_REPEATS] + 1
    for row in off:
        what = f"t jumps by {dt[row - 1]:.4g} s, but fps = {fps:g} means {step:.4g} s"
        fix = "resample the streams to the declared fps or correct fps in dataset.json"
        problems.append(Problem(trial, at(row, "t"), what, fix))
    if problems:
        return None, None, problems
    actions = np.stack([col[n] for n in names], axis=1).astype(np.float32)
    return actions, t, []


def check_state(
    header: list[str], rows: list[list[float]], n_frames: int, trial: str
) -> tuple[dict | None, np.ndarray | None, list[Problem]]:
    """Check state.csv: one row per frame; the optional contact box as valid frame fractions."""
    rel = "state.csv"
    if len(rows) != n_frames:
        what = f"has {len(rows)} rows but the trial has {n_frames} frames"
        return None, None, [Problem(trial, rel, what, "write one row per frame")]
    table = np.asarray(rows, dtype=np.float64).reshape(n_frames, len(header))
    state = {name: table[:, i] for i, name in enumerate(header)}
    present = [c for c in BOX_COLUMNS if c in state]
    if not present:
        return state, None, []
    if len(present) != len(BOX_COLUMNS):
        what = f"has box columns {present} only"
        return None, None, [Problem(trial, rel, what, f"give all of {','.join(BOX_COLUMNS)}")]
    box = np.stack([state[c] for c in BOX_COLUMNS], axis=1)
    valid = np.all(np.isfinite(box), axis=1) & np.all((box >= 0) & (box <= 1), axis=1)
    valid &= (box[:, 0] < box[:, 2]) & (box[:, 1] < box[:, 3])
    bad = np.flatnonzero(~valid)[:1]
    for row in bad:
        where = f"{rel} line {row + 2} (frame {row}), box columns"
        what = f"box {box[row].tolist()} is not 0 <= y0 < y1 <= 1, 0 <= x0 < x1 <= 1"
        return None, None, [Problem(trial, where, what, "give the box as fractions of the frame")]
    return state, box.astype(np.float32), []


@dataclass(frozen=True)
class Stream:
    """One per-frame stream of a trial, for the length check: where it is (``"vision/"``,
    ``"actions.csv"``), what its items are called (``"frames"``, ``"rows"``) and one label per
    item (e.g. ``"vision/000007.png"``, ``"actions.csv line 9"``), so a message can name the
    first item that has no partner."""

    source: str
    unit: str
    labels: list[str]


def check_lengths(streams: list[Stream], meta: dict, min_frames: int, trial: str) -> list[Problem]:
    """All streams agree on the frame count; it matches n_frames if declared; a window fits.

    When two streams agree and the third differs, the third is the one at fault: if shorter it
    is named with its count against theirs (a short actions.csv is the actions' defect, not
    the last frames'); if longer, its first item without a partner is named. When all three
    differ, every stream longer than the shortest is named from its first unpartnered item.
    """
    counts = [len(s.labels) for s in streams]
    if len(set(counts)) > 1:
        agreed = [c for c in counts if counts.count(c) > 1]
        n = agreed[0] if agreed else min(counts)
        reference = [s for s in streams if len(s.labels) == n]
        others = " and ".join(s.source for s in reference)
        short = ", ".join(f"{s.source} has {len(s.labels)} {s.unit}" for s in streams)
        problems = []
        for stream in streams:
            k = len(stream.labels)
            if k > n:
                more = k - n - 1
                extra = stream.labels[n] + (f" (and {more} more)" if more else "")
                what = f"has no partner frame in the other modalities ({short})"
                fix = "remove the extra frame(s) or add the missing ones"
                problems.append(Problem(trial, extra, what, fix))
            elif k < n:
                frames = f"frame {k}" if n - k == 1 else f"frames {k}-{n - 1}"
                what = f"has {k} {stream.unit} but {others} have {n} (none for {frames})"
                fix = f"add the missing {stream.unit} ({n} in all) or remove {frames} from {others}"
                problems.append(Problem(trial, stream.source, what, fix))
        return problems
    n = counts[0]
    problems = []
    declared = meta.get("n_frames")
    if declared is not None and n != declared:
        what = f"trial has {n} frames but n_frames is {declared}"
        fix = "correct n_frames in dataset.json/meta.json or remove the key"
        problems.append(Problem(trial, "meta.json/dataset.json", what, fix))
    if n < min_frames:
        what = f"trial has {n} frames, a window needs {min_frames}"
        fix = "record longer trials or use a shorter seq_len"
        problems.append(Problem(trial, ", ".join(s.source for s in streams), what, fix))
    return problems


def trial_meta(ds_meta: dict, path: Path, trial: str) -> tuple[dict | None, list[Problem]]:
    """Per-trial meta.json (optional) merged over dataset.json; action_names may not change."""
    meta_path = path / "meta.json"
    own: dict = {}
    if meta_path.is_file():
        own, problems = read_json(meta_path, trial)
        if own is None:
            return None, problems
    merged = {**ds_meta, **own}
    problems = check_dataset_meta(merged, trial, "meta.json")
    if merged.get("action_names") != ds_meta["action_names"]:
        what = "overrides action_names"
        fix = "every trial must share the action_names of dataset.json: remove the key"
        problems.append(Problem(trial, "meta.json key 'action_names'", what, fix))
    return (merged if not problems else None), problems


def read_folder_trial(
    path: Path, ds_meta: dict, size: int | None, min_frames: int
) -> tuple[Trial | None, list[Problem]]:
    """Read and check one trial folder; returns the Trial or the list of its defects."""
    name = path.name
    meta, problems = trial_meta(ds_meta, path, name)
    if meta is None:
        return None, problems
    vision_files, p_v = list_frames(path / "vision", name)
    tactile_files, p_t = list_frames(path / "tactile", name)
    actions_path = path / "actions.csv"
    if not actions_path.is_file():
        what = "is missing"
        fix = f"write actions.csv with header frame,t,{','.join(meta['action_names'])}"
        return None, p_v + p_t + [Problem(name, "actions.csv", what, fix)]
    header, rows, p_a = parse_csv(actions_path, name)
    problems = p_v + p_t + p_a
    if problems:
        return None, problems
    actions, t, problems = check_actions(header, rows, meta["action_names"], meta["fps"], name)
    if problems:
        return None, problems
    streams = [
        Stream("vision/", "frames", [f"vision/{f.name}" for f in vision_files]),
        Stream("tactile/", "frames", [f"tactile/{f.name}" for f in tactile_files]),
        Stream("actions.csv", "rows", [f"actions.csv line {i + 2}" for i in range(len(rows))]),
    ]
    problems = check_lengths(streams, meta, min_frames, name)
    if problems:
        return None, problems
    vision, vision_hw, p_v = read_modality(vision_files, name, size)
    tactile, tactile_hw, p_t = read_modality(tactile_files, name, size)
    problems = p_v + p_t
    ref_path = path / "tactile_ref.png"
    ref = None
    if ref_path.is_file() and tactile is not None:
        img = decode_image(ref_path)
        problem = check_image(img, name, ref_path.name)
        if problem is None and img.shape[:2] != tactile_hw:
            what = f"is {img.shape[0]}x{img.shape[1]} but the tactile frames are "
            what += f"{tactile_hw[0]}x{tactile_hw[1]}"
            problem = Problem(name, ref_path.name, what, "save it at the tactile frame size")
        if problem is not None:
            problems.append(problem)
        else:
            ref = resize_frames(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)[None], size)[0]
    state = box = None
    state_path = path / "state.csv"
    if state_path.is_file():
        s_header, s_rows, p_s = parse_csv(state_path, name)
        if not p_s:
            state, box, p_s = check_state(s_header, s_rows, len(rows), name)
        problems += p_s
    if problems:
        return None, problems
    trial = Trial(
        name=name,
        vision=vision,
        tactile=tactile,
        tactile_ref=tactile[0].copy() if ref is None else ref,
        actions=actions,
        t=t,
        meta=meta,
        state=state,
        contact_box=box,
        path=path,
        source_size={"vision": vision_hw, "tactile": tactile_hw},
    )
    return trial, []


def _npz_images(arrays, key: str, trial: str, rel: str, order: str) -> tuple:
    """An image array of a .npz trial: [T, H, W, 3] (or [H, W, 3] for the reference) uint8."""
    if key not in arrays:
        return None, [Problem(trial, f"{rel} array '{key}'", "is missing", f"store '{key}'")]
    images = arrays[key]
    ndim = 3 if key == "tactile_ref" else 4
    if images.dtype != np.uint8 or images.ndim != ndim or images.shape[-1] != 3:
        what = f"has shape {images.shape} and dtype {images.dtype}"
        shape = "[H, W, 3]" if ndim == 3 else "[T, H, W, 3]"
        return None, [Problem(trial, f"{rel} array '{key}'", what, f"store {shape} uint8")]
    return (images[..., ::-1] if order == "BGR" else images), []


def read_npz_trial(
    path: Path, ds_meta: dict, size: int | None, min_frames: int
) -> tuple[Trial | None, list[Problem]]:
    """Read and check one ``.npz`` trial (same content as a folder; see docs/data-format.md)."""
    name, rel = path.stem, path.name
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except Exception as err:  # a damaged archive can raise zipfile, OS or value errors
        return None, [Problem(name, rel, f"cannot be read as .npz ({err})", "re-save the trial")]
    own: dict = {}
    if "meta" in arrays:
        try:
            own = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as err:
            what = f"is not valid JSON ({err.msg} at line {err.lineno} column {err.colno})"
            return None, [Problem(name, f"{rel} array 'meta'", what, "store a JSON object string")]
    merged = {**ds_meta, **(own if isinstance(own, dict) else {})}
    problems = check_dataset_meta(merged)
    if problems or merged["action_names"] != ds_meta["action_names"]:
        what = "meta overrides dataset.json keys with invalid values or other action_names"
        return None, [Problem(name, f"{rel} array 'meta'", what, "fix or remove those keys")]
    v_order = merged.get("vision", {}).get("color_order", "RGB")
    t_order = merged.get("tactile", {}).get("color_order", "RGB")
    vision, p_v = _npz_images(arrays, "vision", name, rel, v_order)
    tactile, p_t = _npz_images(arrays, "tactile", name, rel, t_order)
    problems = p_v + p_t
    for key in ("actions", "t"):
        if key not in arrays:
            problems.append(Problem(name, f"{rel} array '{key}'", "is missing", f"store '{key}'"))
    if problems:
        return None, problems
    names = merged["action_names"]
    actions = arrays["actions"]
    if actions.ndim != 2 or actions.shape[1] != len(names):
        what = f"has shape {actions.shape}, expected [T, {len(names)}] for {names}"
        return None, [Problem(name, f"{rel} array 'actions'", what, "store one column per action")]
    header = ["frame", "t", *names]
    n = actions.shape[0]
    t = arrays["t"].reshape(-1)
    if t.shape[0] != n:
        what = f"has {t.shape[0]} entries but actions has {n} rows"
        return None, [Problem(name, f"{rel} array 't'", what, "store one timestamp per frame")]
    rows = np.column_stack([np.arange(n), t, actions]).tolist()
    actions, t, problems = check_actions(header, rows, names, merged["fps"], name)
    if problems:
        # check_actions speaks of CSV lines; here the same rows are frames of the npz arrays.
        where = f"{rel} arrays 'actions'/'t'"
        return None, [Problem(p.trial, where, p.what, p.fix) for p in problems]
    streams = [
        Stream(f"{rel} array '{key}'", unit, [f"{rel} array '{key}' frame {i}" for i in range(n)])
        for key, unit, n in (
            ("vision", "frames", len(vision)),
            ("tactile", "frames", len(tactile)),
            ("actions", "rows", len(actions)),
        )
    ]
    problems = check_lengths(streams, merged, min_frames, name)
    if problems:
        return None, problems
    if "tactile_ref" in arrays:
        ref, problems = _npz_images(arrays, "tactile_ref", name, rel, t_order)
        if problems:
            return None, problems
        if ref.shape != tactile.shape[1:]:
            what = f"has shape {ref.shape}, the tactile frames {tactile.shape[1:]}"
            return None, [Problem(name, f"{rel} array 'tactile_ref'", what, "match the frames")]
    else:
        ref = tactile[0]
    state = box = None
    state_keys = sorted(k for k in arrays if k.startswith("state_"))
    if state_keys:
        s_header = [k[len("state_") :] for k in state_keys]
        if any(arrays[k].shape != (n,) for k in state_keys):
            what = "state_* arrays must each have shape [T]"
            return None, [Problem(name, rel, what, "store one value per frame")]
        s_rows = np.stack([arrays[k].astype(np.float64) for k in state_keys], axis=1).tolist()
        state, box, problems = check_state(s_header, s_rows, n, name)
        if problems:
            return None, problems
    trial = Trial(
        name=name,
        vision=resize_frames(np.ascontiguousarray(vision), size),
        tactile=resize_frames(np.ascontiguousarray(tactile), size),
        tactile_ref=resize_frames(np.ascontiguousarray(ref)[None], size)[0],
        actions=actions,
        t=t,
        meta=merged,
        state=state,
        contact_box=box,
        path=path,
        source_size={"vision": vision.shape[1:3], "tactile": tactile.shape[1:3]},
    )
    return trial, []


def read_trial(
    path: Path, ds_meta: dict, size: int | None = None, min_frames: int = 15
) -> tuple[Trial | None, list[Problem]]:
    """Read and check one trial (folder or .npz). ``size`` resizes frames to size x size."""
    reader = read_npz_trial if path.suffix == ".npz" else read_folder_trial
    return reader(path, ds_meta, size, min_frames)


def read_splits(root: Path, names: list[str]) -> tuple[dict | None, list[Problem]]:
    """Read optional splits.json; every listed trial must exist and belong to one split only."""
    path = root / "splits.json"
    if not path.is_file():
        return None, []
    splits, problems = read_json(path, "dataset")
    if splits is None:
        return None, [Problem("dataset", p.where, p.what, p.fix) for p in problems]
    known, seen = set(names), {}
    for key, members in splits.items():
        where = f"splits.json key '{key}'"
        if key not in ("train", "val", "test"):
            problems.append(Problem("dataset", where, "is not train, val or test", "rename it"))
            continue
        if not isinstance(members, list) or not all(isinstance(m, str) for m in members):
            problems.append(Problem("dataset", where, "is not a list of names", "list names"))
            continue
        for member in members:
            if member not in known:
                what = f"names trial '{member}', which does not exist"
                problems.append(Problem("dataset", where, what, "remove it or add the trial"))
            elif member in seen:
                what = f"lists '{member}', already in '{seen[member]}'"
                problems.append(Problem("dataset", where, what, "put each trial in one split"))
            seen.setdefault(member, key)
    if problems:
        return None, problems
    return {key: list(splits.get(key, [])) for key in ("train", "val", "test")}, []


def load_dataset(
    root: str | Path,
    image_size: int | None = 64,
    skip_defective: bool = False,
    min_frames: int = 15,
) -> Dataset:
    """Validate and decode every trial under ``root`` into memory.

    Frames are resized to image_size x image_size with cv2.INTER_AREA (None keeps the stored size).
    Raises DataError on the first defective trial unless skip_defective, in which case each skipped
    trial and its reason are printed to stderr and recorded in ``Dataset.skipped``.
    """
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: no such dataset folder. Fix: pass the folder with dataset.json.")
    ds_meta, problems = read_dataset_meta(root)
    if problems:
        raise DataError("\n".join(str(p) for p in problems))
    paths, problems = find_trials(root)
    if not paths:
        raise DataError(f"{root}: no trials found. Fix: add trial folders or .npz files.")
    _, split_problems = read_splits(root, list(paths))
    problems += split_problems
    if problems:
        raise DataError("\n".join(str(p) for p in problems))
    trials, skipped = {}, {}
    for name, path in paths.items():
        trial, problems = read_trial(path, ds_meta, image_size, min_frames)
        if trial is not None:
            trials[name] = trial
            continue
        report = "\n".join(f"  {p}" for p in problems)
        if not skip_defective:
            raise DataError(
                f"{name} is defective (skip_defective=True skips such trials; "
                f"`python -m vtjax.data validate {root}` reports all of them):\n{report}"
            )
        skipped[name] = "; ".join(f"{p.where}: {p.what}" for p in problems)
        print(f"skipped defective trial {name}:\n{report}", file=sys.stderr)
    if not trials:
        raise DataError(f"{root}: every trial is defective. Fix: see the messages above.")
    return Dataset(
        root=root,
        meta=ds_meta,
        trials=trials,
        action_names=list(ds_meta["action_names"]),
        skipped=skipped,
    )


@dataclass
class Report:
    """Result of :func:`validate`: dataset-level problems and, per trial, its problems (or none)."""

    root: Path
    dataset_problems: list[Problem]
    trial_problems: dict[str, list[Problem]]
    trial_info: dict[str, str]

    @property
    def ok(self) -> bool:
        return not self.dataset_problems and not any(self.trial_problems.values())


def describe(trial: Trial) -> str:
    """One-line summary of a sound trial for the validator's report."""
    (vh, vw), (th, tw) = trial.source_size["vision"], trial.source_size["tactile"]
    extras = [x for x, v in (("state", trial.state), ("box", trial.contact_box)) if v is not None]
    tail = f", with {' and '.join(extras)}" if extras else ""
    return f"{trial.n_frames} frames, vision {vh}x{vw}, tactile {th}x{tw}{tail}"


def validate(root: str | Path, min_frames: int = 15) -> Report:
    """Run every check on every trial (frames at their stored size), without stopping early."""
    root = Path(root)
    if not root.is_dir():
        what = "is not a folder"
        problem = Problem("dataset", str(root), what, "pass the folder that holds dataset.json")
        return Report(root, [problem], {}, {})
    ds_meta, problems = read_dataset_meta(root)
    paths, found_problems = find_trials(root)
    problems += found_problems
    if not paths:
        problems.append(Problem("dataset", str(root), "holds no trials", "add trial folders"))
    _, split_problems = read_splits(root, list(paths))
    problems += split_problems
    if ds_meta is None:
        return Report(root, problems, {}, {})
    trial_problems, info = {}, {}
    for name, path in paths.items():
        trial, trial_problems[name] = read_trial(path, ds_meta, None, min_frames)
        if trial is not None:
            info[name] = describe(trial)
    return Report(root, problems, trial_problems, info)
