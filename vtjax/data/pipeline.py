"""The numpy window pipeline: trial splits, action statistics, windows, batches, occlusion.

Trials are split first and windows cut inside each trial afterwards, so no window crosses a trial or
a split. Batches are plain numpy arrays; the model code moves them to the device.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from .format import DataError, Dataset, Trial, read_splits

PAPER_SPLIT = (40, 15, 5)
SPLIT_NAMES = ("train", "val", "test")


def split_counts(n: int, ratio: Sequence[float]) -> list[int]:
    """Split n items in proportion to ratio (largest remainder), each positive share getting >= 1.

    [40, 15, 5] of 60 gives exactly 40/15/5; of 8 it gives 5/2/1.
    """
    ratio = np.asarray(ratio, dtype=np.float64)
    exact = n * ratio / ratio.sum()
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    # Tiny datasets: borrow from the largest split so that val/test are not silently empty.
    for i in np.flatnonzero((counts == 0) & (ratio > 0)):
        donor = int(np.argmax(counts))
        if counts[donor] > 1:
            counts[donor] -= 1
            counts[i] += 1
    return counts.tolist()


def split_names(names: Sequence[str], ratio=PAPER_SPLIT, seed: int = 0) -> dict[str, list[str]]:
    """Seeded split of trial names into train/val/test (a permutation of the sorted names)."""
    order = np.random.default_rng(seed).permutation(len(names))
    shuffled = [sorted(names)[i] for i in order]
    counts = split_counts(len(names), ratio)
    bounds = np.cumsum([0, *counts])
    return {key: shuffled[bounds[i] : bounds[i + 1]] for i, key in enumerate(SPLIT_NAMES)}


def split_trials(ds: Dataset, ratio=PAPER_SPLIT, seed: int = 0) -> dict[str, list[str]]:
    """{"train": [...], "val": [...], "test": [...]} trial names; ``splits.json`` wins if present.

    Trials that load_dataset skipped as defective are dropped from splits.json's lists.
    """
    splits, problems = read_splits(ds.root, list(ds.trials) + list(ds.skipped))
    if problems:
        raise DataError("\n".join(str(p) for p in problems))
    if splits is None:
        return split_names(list(ds.trials), ratio, seed)
    return {key: [n for n in members if n in ds.trials] for key, members in splits.items()}


ACTION_FORMS = ("pose", "displacement")


def action_features(actions: np.ndarray, form: str = "pose") -> np.ndarray:
    """[T, A] recorded actions of one trial (frame 0 first) -> what the model is fed, [T, A].

    "pose": the recorded values (the end-effector pose, as in the paper). "displacement": the
    change since the previous frame, a_t - a_{t-1}, with 0 at frame 0; fed at step t with
    `model.action_offset` = 1 it is the motion over the predicted step (docs/model.md).
    """
    if form not in ACTION_FORMS:
        raise ValueError(f"action form {form!r}: choose one of {ACTION_FORMS}")
    actions = np.asarray(actions, dtype=np.float64)
    if form == "pose":
        return actions
    return np.concatenate([np.zeros_like(actions[:1]), np.diff(actions, axis=0)])


@dataclass(frozen=True)
class ActionStats:
    """Per-dimension mean and std [A] float32 of the action features (`form`, see
    `action_features`), fitted on the train split."""

    mean: np.ndarray
    std: np.ndarray
    names: tuple[str, ...] = ()
    form: str = "pose"

    def to_dict(self) -> dict:
        """Plain JSON-able lists, for checkpoints and evaluation."""
        return {
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "names": list(self.names),
            "form": self.form,
        }

    @classmethod
    def from_dict(cls, d: dict) -> ActionStats:
        mean = np.asarray(d["mean"], dtype=np.float32)
        std = np.asarray(d["std"], dtype=np.float32)
        # Runs written before action forms existed fed poses.
        return cls(mean, std, tuple(d.get("names", ())), d.get("form", "pose"))


def action_stats(
    ds: Dataset, names: Sequence[str], min_std: float = 1e-3, form: str = "pose"
) -> ActionStats:
    """Mean and std of the action features over every frame of the given (train) trials.

    A dimension whose std is below min_std (in the action's own units, per frame for
    displacements) is nearly constant, e.g. rz in straight pushes, which is pure encoder noise:
    dividing by its tiny std would blow that noise up to unit variance, so such a std is raised
    to min_std.
    """
    if not names:
        raise ValueError("action_stats needs at least one trial (the train split is empty)")
    actions = np.concatenate([action_features(ds.trials[n].actions, form) for n in names])
    std = np.maximum(actions.std(axis=0), min_std)
    return ActionStats(
        actions.mean(axis=0).astype(np.float32),
        std.astype(np.float32),
        tuple(ds.action_names),
        form,
    )


def normalize_actions(actions: np.ndarray, stats: ActionStats) -> np.ndarray:
    """[T, A] raw actions of one trial from its frame 0 -> z-scored float32 features (of
    `stats.form`) with the train statistics."""
    return ((action_features(actions, stats.form) - stats.mean) / stats.std).astype(np.float32)


def denormalize_actions(actions: np.ndarray, stats: ActionStats) -> np.ndarray:
    """Inverse of :func:`normalize_actions` up to the features: poses, or displacements."""
    return (actions * stats.std + stats.mean).astype(np.float32)


def window_starts(n_frames: int, seq_len: int, stride: int = 1) -> list[int]:
    """First frames of the windows of one trial: (n_frames - seq_len) // stride + 1 of them."""
    return list(range(0, n_frames - seq_len + 1, stride))


WINDOW_SELECTIONS = ("all", "before_contact", "before_separation")


def select_starts(
    trial: Trial, seq_len: int, stride: int = 1, windows: str = "all", change_within: int = 0
) -> list[int]:
    """First frames of the windows of `trial` that `windows` keeps.

    "all": every window (`window_starts`). "before_contact": only windows whose first frame has
    no contact and that contain a contact onset; "before_separation": only windows whose first
    frame is in contact and that contain a loss of contact. Both read state.csv's `contact`
    column (1 in contact): the windows where one sense, early in the window, tells the other
    what comes (docs/data-format.md section 4). ``change_within`` > 0 keeps of those only the
    windows whose contact change comes within their first ``change_within`` frames after the
    first one, so that most of the window follows it; 0 allows it anywhere in the window.
    """
    if windows not in WINDOW_SELECTIONS:
        raise ValueError(f"windows={windows!r}: choose one of {WINDOW_SELECTIONS}")
    if not 0 <= change_within < seq_len:
        raise ValueError(f"change_within={change_within}: must be in 0..{seq_len - 1}")
    if change_within and windows == "all":
        raise ValueError("change_within needs windows='before_contact' or 'before_separation'")
    starts = window_starts(trial.n_frames, seq_len, stride)
    if windows == "all":
        return starts
    if trial.state is None or "contact" not in trial.state:
        raise DataError(
            f"{trial.name}: state.csv has no 'contact' column, which data.windows="
            f"{windows!r} reads to find contact changes. Fix: add a per-frame 'contact' "
            "column to state.csv (1 in contact, 0 not), or set data.windows=all"
        )
    touching = np.nan_to_num(np.asarray(trial.state["contact"], dtype=np.float64)) > 0.5
    onset = windows == "before_contact"  # the contact state the kept windows change to
    reach = change_within or seq_len - 1  # frames after the first in which the change must come
    return [
        s
        for s in starts
        if touching[s] != onset and (touching[s + 1 : s + 1 + reach] == onset).any()
    ]


CONTACT_COLUMNS = ("contact", "indentation_mm")  # what `model.contact_head` learns to predict


def contact_targets(trial: Trial) -> np.ndarray:
    """The per-frame contact targets of `trial` `[T, 2]` float32: state.csv's `contact` (1 in
    contact, 0 not) and `indentation_mm` (the gel's indentation in mm), the targets of the
    auxiliary contact head (docs/model.md, section 8)."""
    state = trial.state or {}
    missing = [c for c in CONTACT_COLUMNS if c not in state]
    where = f"{trial.path / 'state.csv'}" if trial.path is not None else f"{trial.name}: state.csv"
    if missing:
        raise DataError(
            f"{where} has no {missing} column: model.contact_head=true learns the per-frame "
            f"{' and '.join(CONTACT_COLUMNS)} columns. Fix: add them to state.csv, or set "
            "model.contact_head=false"
        )
    table = np.stack([np.asarray(state[c], dtype=np.float64) for c in CONTACT_COLUMNS], axis=1)
    bad = np.flatnonzero(~np.isfinite(table).all(axis=1))
    if bad.size:
        row = int(bad[0])
        values = dict(zip(CONTACT_COLUMNS, table[row].tolist(), strict=True))
        raise DataError(
            f"{where} line {row + 2} (frame {row}): {values} is not finite. Fix: give a "
            "number in every contact column of every frame"
        )
    return table.astype(np.float32)


def box_mask(box: Sequence[float], height: int, width: int) -> np.ndarray:
    """[H, W] float32, 1 on every pixel that the (y0, x0, y1, x1) fraction box touches."""
    y0, x0, y1, x1 = box
    mask = np.zeros((height, width), dtype=np.float32)
    r0, r1 = int(np.floor(y0 * height)), int(np.ceil(y1 * height))
    c0, c1 = int(np.floor(x0 * width)), int(np.ceil(x1 * width))
    mask[max(r0, 0) : min(r1, height), max(c0, 0) : min(c1, width)] = 1.0
    return mask


def check_box(box: Sequence[float]) -> tuple[float, float, float, float]:
    box = tuple(float(v) for v in box)
    if len(box) != 4 or not (0 <= box[0] < box[2] <= 1 and 0 <= box[1] < box[3] <= 1):
        raise ValueError(f"occlusion box {box} must be (y0, x0, y1, x1) fractions, y0<y1, x0<x1")
    return box


class WindowIterator:
    """Seeded, resumable batches of seq_len-frame windows from the given trials.

    ``iter(it)`` yields the rest of the current epoch (a whole epoch on a fresh iterator);
    ``it.batches()`` yields forever, epoch after epoch (for training). Epoch e visits the windows in
    the permutation drawn from (seed, e) when shuffle, else in trial order and start order.

    Each batch is a dict of numpy arrays:
      vision, tactile [B, T, H, W, 3] float32 in [0, 1]   (vision always clean: the targets)
      action [B, T, A] float32, normalised with ``stats``
      trial [B] int32 index into ``trial_names``; start [B] int32 first frame of the window
      with occlusion: vision_input [B, T, H, W, 3] (box zeroed), occlusion_mask [B, T, H, W, 1].
      with contact_state: contact_state [B, T, 2] float32 (`contact_targets`).
      with tactile_ref: tactile_ref [B, H, W, 3] float32, each window's trial's no-contact frame.
    With drop_remainder every batch has batch_size windows; without it the last may be smaller.

    ``batch_size`` is the global batch. In a run of ``process_count`` processes, the process
    ``process_index`` yields only its rows ``[i * b, (i + 1) * b)``, b = batch_size /
    process_count, of every global batch: all processes walk the same window order, so together
    they see exactly the batches of a one-process run (a smaller last batch may leave a process
    fewer rows, or none).

    ``windows`` and ``change_within`` pick the windows of each trial (`select_starts`).

    ``get_state()`` returns {"epoch", "position"} of the next global batch to be consumed; after
    ``set_state`` the iterator yields exactly what an uninterrupted one would, on any number of
    processes. A background thread prepares up to ``prefetch`` batches ahead in the same order
    (prefetch=0: none). One stream runs at a time: starting a new one (or set_state, close) ends
    the previous one.
    """

    def __init__(
        self,
        ds: Dataset,
        names: Sequence[str],
        stats: ActionStats,
        seq_len: int = 15,
        stride: int = 1,
        batch_size: int = 8,
        seed: int = 0,
        shuffle: bool = True,
        drop_remainder: bool = True,
        occlusion=None,
        prefetch: int = 2,
        windows: str = "all",
        change_within: int = 0,
        process_index: int = 0,
        process_count: int = 1,
        contact_state: bool = False,
        tactile_ref: bool = False,
    ):
        if seq_len < 1 or stride < 1 or batch_size < 1:
            raise ValueError("seq_len, stride and batch_size must be positive")
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index={process_index} must be in 0..{process_count - 1}")
        if batch_size % process_count:
            raise ValueError(
                f"batch_size={batch_size} does not divide over {process_count} processes: "
                f"use a multiple of {process_count}"
            )
        self.process_index, self.process_count = process_index, process_count
        self.local_batch_size = batch_size // process_count
        self.trial_names = list(names)
        self.trials = [ds.trials[n] for n in self.trial_names]
        short = [t.name for t in self.trials if t.n_frames < seq_len]
        if short:
            raise ValueError(f"trials shorter than seq_len={seq_len}: {short}")
        shapes = {(t.vision.shape[1:], t.tactile.shape[1:]) for t in self.trials}
        if len(shapes) > 1:
            raise ValueError(f"frame sizes differ between trials {shapes}: load with image_size")
        self.stats = stats
        self.seq_len, self.stride, self.batch_size = seq_len, stride, batch_size
        self.seed, self.shuffle, self.drop_remainder = seed, shuffle, drop_remainder
        self.prefetch = prefetch
        self.occlusion = occlusion if occlusion in (None, "state") else check_box(occlusion)
        if occlusion == "state":
            missing = [t.name for t in self.trials if t.contact_box is None]
            if missing:
                raise ValueError(f"occlusion='state' needs state.csv boxes; missing in {missing}")
        # Normalise once: every window then slices ready-made float32 actions.
        self._actions = [normalize_actions(t.actions, stats) for t in self.trials]
        self._contact = [contact_targets(t) for t in self.trials] if contact_state else None
        self._tactile_ref = None
        if tactile_ref:
            self._tactile_ref = [t.tactile_ref.astype(np.float32) / 255 for t in self.trials]
        self.windows = np.array(
            [
                (i, s)
                for i, t in enumerate(self.trials)
                for s in select_starts(t, seq_len, stride, windows, change_within)
            ],
            dtype=np.int64,
        ).reshape(-1, 2)
        self.num_windows = len(self.windows)
        full, rest = divmod(self.num_windows, batch_size)
        self.steps_per_epoch = full if drop_remainder else full + (rest > 0)
        if self.steps_per_epoch == 0:
            raise ValueError(
                f"{self.num_windows} windows do not fill one batch of {batch_size}: "
                "lower batch_size or pass drop_remainder=False"
            )
        self._epoch, self._position = 0, 0
        self._stop = None
        self._order = None

    def __len__(self) -> int:
        return self.steps_per_epoch

    def get_state(self) -> dict:
        return {"epoch": self._epoch, "position": self._position}

    def set_state(self, state: dict) -> None:
        self.close()
        epoch, position = int(state["epoch"]), int(state["position"])
        if not (epoch >= 0 and 0 <= position <= self.steps_per_epoch):
            raise ValueError(f"iterator state {state} is outside 0..{self.steps_per_epoch}")
        # A position at an epoch's end is the start of the next epoch.
        self._epoch, self._position = self._next(epoch, position - 1)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Window indices in the order epoch ``epoch`` visits them."""
        cached = self._order
        if cached is not None and cached[0] == epoch:
            return cached[1]
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(self.num_windows)
        else:
            order = np.arange(self.num_windows)
        self._order = (epoch, order)  # one tuple assignment: safe to share with the thread
        return order

    def batch_at(self, epoch: int, step: int) -> dict:
        """This process's rows of the global batch at (epoch, step), computed directly (no
        iterator state involved)."""
        order = self.epoch_order(epoch)
        rows = order[step * self.batch_size : (step + 1) * self.batch_size]
        first = self.process_index * self.local_batch_size
        return self._assemble(self.windows[rows[first : first + self.local_batch_size]])

    def _assemble(self, picked: np.ndarray) -> dict:
        T = self.seq_len
        first = self.trials[0]
        b = len(picked)
        vision = np.empty((b, T, *first.vision.shape[1:]), dtype=np.float32)
        tactile = np.empty((b, T, *first.tactile.shape[1:]), dtype=np.float32)
        action = np.empty((b, T, first.actions.shape[1]), dtype=np.float32)
        for k, (i, s) in enumerate(picked):
            trial = self.trials[i]
            np.divide(trial.vision[s : s + T], np.float32(255), out=vision[k])
            np.divide(trial.tactile[s : s + T], np.float32(255), out=tactile[k])
            action[k] = self._actions[i][s : s + T]
        batch = {
            "vision": vision,
            "tactile": tactile,
            "action": action,
            "trial": picked[:, 0].astype(np.int32),
            "start": picked[:, 1].astype(np.int32),
        }
        if self._contact is not None:
            batch["contact_state"] = np.stack([self._contact[i][s : s + T] for i, s in picked])
        if self._tactile_ref is not None:
            batch["tactile_ref"] = np.stack([self._tactile_ref[i] for i in picked[:, 0]])
        if self.occlusion is not None:
            mask = self._occlusion_mask(picked, vision.shape[2], vision.shape[3])
            batch["occlusion_mask"] = mask
            batch["vision_input"] = vision * (1.0 - mask)
        return batch

    def _occlusion_mask(self, picked: np.ndarray, height: int, width: int) -> np.ndarray:
        mask = np.empty((len(picked), self.seq_len, height, width, 1), dtype=np.float32)
        if self.occlusion != "state":
            mask[:] = box_mask(self.occlusion, height, width)[..., None]
            return mask
        for k, (i, s) in enumerate(picked):
            boxes = self.trials[i].contact_box[s : s + self.seq_len]
            for j, box in enumerate(boxes):
                mask[k, j, ..., 0] = box_mask(box, height, width)
        return mask

    def _schedule(self, forever: bool) -> Iterator[tuple[int, int]]:
        """(epoch, step) pairs from the current state: to the end of this epoch, or forever."""
        epoch, step = self._epoch, self._position
        while True:
            yield epoch, step
            step += 1
            if step == self.steps_per_epoch:
                if not forever:
                    return
                epoch, step = epoch + 1, 0

    def _stream(self, forever: bool) -> Iterator[dict]:
        self.close()
        schedule = self._schedule(forever)
        if self.prefetch <= 0:
            items = ((key, self.batch_at(*key)) for key in schedule)
        else:
            items = self._prefetched(schedule)
        for key, batch in items:
            # Advance before yielding: get_state() then names the next batch to be consumed.
            self._epoch, self._position = self._next(*key)
            yield batch

    def _next(self, epoch: int, step: int) -> tuple[int, int]:
        step += 1
        return (epoch + 1, 0) if step >= self.steps_per_epoch else (epoch, step)

    def _prefetched(self, schedule: Iterator[tuple[int, int]]) -> Iterator[tuple]:
        """Run ``schedule`` in a daemon thread, ``prefetch`` batches ahead, in the same order."""
        out: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        self._stop = stop
        worker = threading.Thread(
            target=self._produce, args=(schedule, out, stop), daemon=True, name="vtjax-prefetch"
        )
        worker.start()
        try:
            while True:
                try:
                    item = out.get(timeout=0.1)
                except queue.Empty:
                    if stop.is_set():  # closed by close()/set_state(): end this stream
                        return
                    continue
                if item is None:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()

    def _produce(self, schedule, out: queue.Queue, stop: threading.Event) -> None:
        try:
            for key in schedule:
                item = (key, self.batch_at(*key))
                while not stop.is_set():
                    try:
                        out.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            out.put(None)
        except Exception as err:  # hand the failure to the consumer instead of hanging it
            out.put(err)

    def __iter__(self) -> Iterator[dict]:
        """The remaining batches of the current epoch."""
        return self._stream(forever=False)

    def batches(self) -> Iterator[dict]:
        """Batches forever, epoch after epoch, from the current state."""
        return self._stream(forever=True)

    def close(self) -> None:
        """Stop the prefetch thread of the active stream, if any."""
        if self._stop is not None:
            self._stop.set()
            self._stop = None
