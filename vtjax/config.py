"""Typed, frozen experiment configuration.

A config is four sections (`data`, `model`, `train`, `eval`) of frozen dataclasses, so a whole
`Config` is hashable and can be a static argument of `jax.jit`. Experiment files in `configs/` are
JSON objects with the same sections; a file may name a `"base"` file (relative to itself) whose
values it overrides. Command-line overrides (`--set train.batch_size=4`) change one field each.
Unknown sections or keys and values of the wrong type are errors that list what is valid.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import types
import typing
from typing import Any

from vtjax.errors import VtjaxError

MODALITIES = ("vision", "tactile")
CONDITIONS = ("none", *MODALITIES)
FUSIONS = ("concat", "conv", "convlstm_cbam")
SCHEDULES = ("none", "finn")
SYNTH_OBJECTS = ("screw", "ball", "mixed", "roll_out", "approach")  # vtjax.data.synth.OBJECT_MIXES
SYNTH_FRAMINGS = ("interaction", "wide")  # vtjax.data.synth.physics.FRAMINGS
COMPUTE_DTYPES = ("float32", "bfloat16")
CONV_ALGORITHMS = ("direct", "winograd", "auto")  # vtjax.model.winograd; docs/speed.md
LOSS_REGIONS = ("moving", "box")
# Model fields that say how the condition sense is fed (docs/model.md, section 8): each needs a
# condition sense, and a config without one has them off.
CONDITION_FEEDS = (
    "condition_next",
    "condition_change",
    "condition_range",
    "condition_pool",
    "condition_imprint",
    "condition_skip",
)


class ConfigError(VtjaxError, ValueError):
    """A config file, key or value is invalid; the message says which and what is valid."""


# What a field may change, marked on the fields that do not change everything (unmarked fields
# change the numbers of every step and the compiled code):
BOOKKEEPING = "bookkeeping"  # neither: run length, logging, checkpoint cadence, prefetching, name
HOST = "host"  # the numbers, but no compiled function reads it: seeds, data selection, reports
PLACEMENT = "placement"  # where the steps run, not what they compute (up to float rounding)
MARK = "vtjax"  # the key of the mark in a field's metadata


def _marked(default: Any, mark: str) -> Any:
    return dataclasses.field(default=default, metadata={MARK: mark})


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the trials come from and how windows are cut.

    `root` empty means the built-in synthetic dataset, generated once under `synthetic_dir`.
    `occlusion_box` is `(y0, x0, y1, x1)` in fractions of the frame; empty means the per-frame
    contact box from `state.csv`. `action_form` is what the model is fed of the recorded
    actions: "pose" (the paper's end-effector pose) or "displacement" (its change since the
    previous frame; docs/model.md says why). `windows` = "before_contact" keeps only the
    windows whose first frame has no contact and which contain a contact onset (state.csv's
    `contact` column), "before_separation" those that start in contact and contain a loss of
    it; `change_within` > 0 keeps of those only the windows whose change comes within their
    first `change_within` frames after the first (0: anywhere); `synthetic_framing` is the
    built-in data's camera framing (docs/data-format.md, section 5).
    """

    root: str = _marked("", HOST)
    image_size: int = 64
    seq_len: int = 15
    stride: int = 1
    split_ratio: tuple[int, int, int] = _marked((40, 15, 5), HOST)
    split_seed: int = _marked(0, HOST)
    skip_defective: bool = _marked(False, HOST)
    occlude: bool = False
    occlusion_box: tuple[float, ...] = ()
    action_form: str = _marked("pose", HOST)
    windows: str = _marked("all", HOST)
    change_within: int = _marked(0, HOST)
    prefetch: int = _marked(2, BOOKKEEPING)
    synthetic_dir: str = _marked("data/synthetic", HOST)
    synthetic_trials: int = _marked(60, HOST)
    synthetic_objects: str = _marked("screw", HOST)
    synthetic_seed: int = _marked(0, HOST)
    synthetic_framing: str = _marked("interaction", HOST)


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Architecture (docs/model.md). One code path serves every ablation through these fields.

    `width` multiplies every channel count (1.0 is the paper model; 0.25 a small CPU model).
    `action_offset` = 1 feeds the action of the predicted frame t+1 at step t.
    `compute_dtype` is the dtype convolutions and matmuls compute in ("bfloat16" for mixed
    precision); parameters, optimiser state, loss and metrics stay float32.
    `condition_next` also feeds the condition frame of the predicted step, `condition_change`
    also feeds each condition frame's change since the window's first one, `condition_range`
    also feeds each pixel's range over the window's condition frames so far, `condition_pool`
    appends the condition latent's spatial mean and max to the action at the bottleneck,
    `condition_imprint` appends the tactile imprint's depth now and deepest so far (two numbers
    from each tactile frame minus the trial's no-contact reference) to the action there,
    `condition_skip` adds the condition encoder's features to the mask decoder's skips,
    `cbam_min_hidden` is the least hidden width of CBAM's channel MLP, `generated_image`
    composites a decoded image as one more candidate (Finn et al.'s "from scratch" image),
    `contact_head` adds an auxiliary head on the fused latent that predicts the predicted
    frame's contact and indentation (a departure from the paper, trained with
    `train.contact_weight`); their defaults are the paper's model (docs/model.md, section 8).
    `conv_algorithm` is how the stride-1 3x3 and 5x5 convolutions (the ConvLSTM gates) run:
    "direct", "winograd" (F(4x4, r x r) minimal filtering, fewer multiplies, more rounding) or
    "auto" (Winograd where it measured faster; docs/speed.md).
    `peel_first_step` runs the rollout's first step, whose ConvLSTM states are all zero,
    outside the scan without the zero hidden half of its gate convolutions: the same values,
    3 % fewer FLOPs, a longer compile; it pays for the paper-sized models, not the quarter-width
    CPU ones (docs/speed.md).
    """

    target: str = "vision"
    condition: str = "tactile"
    use_action: bool = True
    action_dim: int = 6
    action_offset: int = 1
    fusion: str = "convlstm_cbam"
    fusion_lstm_layers: int = 1
    num_kernels: int = 10
    kernel_size: int = 5
    width: float = 1.0
    cbam_reduction: int = 16
    cbam_min_hidden: int = 1
    condition_next: bool = False
    condition_change: bool = False
    condition_range: bool = False
    condition_pool: bool = False
    condition_imprint: bool = False
    condition_skip: bool = False
    generated_image: bool = False
    contact_head: bool = False
    layer_norm_epsilon: float = 1e-5
    unroll: bool = False
    remat: bool = False
    compute_dtype: str = "float32"
    conv_algorithm: str = "direct"
    peel_first_step: bool = False


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation, teacher forcing (docs/model.md), logging and checkpoint cadence.

    `batch_size` is the global batch over all devices; `devices` = 0 trains on every device of
    the run, N on the first N. `region_weight` > 0 weights the loss of the pixels of
    `loss_region` ("moving": the target's moving region; "box": the occlusion box) by
    1 + `region_weight` (docs/model.md, section 8); 0 is the paper's plain MSE.
    `contact_weight` scales the contact head's loss (`model.contact_head`) added to the MSE:
    0.01 puts a learnt head's cross-entropy (about 0.05) near the size of the frames' MSE
    (1e-4 to 1e-3), so that it shapes the shared encoders without outweighing the frames.
    `freeze_condition_encoder` keeps the condition encoder at its initialisation (its updates
    are zero), a departure from the paper for measuring whether the trained encoder's loss of
    its input is what keeps a model from its other sense (docs/model.md, section 8).
    `tensorboard` writes TensorBoard event files beside metrics.jsonl
    (`vtjax.eval.tensorboard`): true, false, or "auto" (when tensorboardX is installed).
    """

    steps: int = _marked(2000, BOOKKEEPING)
    batch_size: int = 8
    seed: int = _marked(0, HOST)
    learning_rate: float = 1e-3
    context_frames: int = 4
    schedule: str = "none"
    schedule_k: float = 900.0
    loss_after_context: bool = False
    region_weight: float = 0.0
    loss_region: str = "moving"
    contact_weight: float = 0.01
    freeze_condition_encoder: bool = False
    log_every: int = _marked(10, BOOKKEEPING)
    eval_every: int = _marked(500, BOOKKEEPING)
    eval_batches: int = _marked(8, BOOKKEEPING)
    checkpoint_every: int = _marked(500, BOOKKEEPING)
    max_to_keep: int = _marked(2, BOOKKEEPING)
    devices: int = _marked(0, PLACEMENT)
    tensorboard: bool | str = _marked("auto", BOOKKEEPING)


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol: only frame 0 is ground truth by default, as in the paper."""

    split: str = _marked("test", HOST)
    context_frames: int = 1
    batch_size: int = _marked(8, HOST)
    num_samples: int = _marked(4, HOST)
    error_thresholds: tuple[int, ...] = _marked((15, 20), HOST)
    seed: int = _marked(0, HOST)


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole experiment: data, model, training and evaluation."""

    data: DataConfig = DataConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    eval: EvalConfig = EvalConfig()
    name: str = _marked("", BOOKKEEPING)

    def __post_init__(self) -> None:
        validate(self)


SECTIONS = {
    "data": DataConfig,
    "model": ModelConfig,
    "train": TrainConfig,
    "eval": EvalConfig,
}


def marked(*marks: str) -> frozenset[str]:
    """Dotted names (`"train.steps"`, `"name"`) of the fields carrying one of `marks`."""
    out = {f.name for f in dataclasses.fields(Config) if f.metadata.get(MARK) in marks}
    for section, cls in SECTIONS.items():
        out |= {
            f"{section}.{f.name}" for f in dataclasses.fields(cls) if f.metadata.get(MARK) in marks
        }
    return frozenset(out)


def resumable() -> frozenset[str]:
    """The fields a resumed run may change: they leave the numbers of the steps taken alone."""
    return marked(BOOKKEEPING, PLACEMENT)


def reset(config: Config, *marks: str) -> Config:
    """`config` with every field carrying one of `marks` back at its default."""

    def defaults(obj) -> dict:
        return {f.name: f.default for f in dataclasses.fields(obj) if f.metadata.get(MARK) in marks}

    sections = {
        name: dataclasses.replace(getattr(config, name), **defaults(cls))
        for name, cls in SECTIONS.items()
    }
    return dataclasses.replace(config, **sections, **defaults(Config))


def min_image_size() -> int:
    """The smallest `data.image_size`: a multiple of 8 (three stride-2 encoder stages) that
    holds SSIM's window."""
    from vtjax.metrics import SSIM_WINDOW

    return -(-SSIM_WINDOW // 8) * 8


def _fail(condition: bool, message: str) -> None:
    if not condition:
        raise ConfigError(message)


def validate(config: Config) -> None:
    """Checks combinations that no single field's type can express."""
    m, d, t, e = config.model, config.data, config.train, config.eval
    _fail(m.target in MODALITIES, f"model.target={m.target!r}: choose one of {MODALITIES}")
    _fail(m.condition in CONDITIONS, f"model.condition={m.condition!r}: choose one of {CONDITIONS}")
    _fail(
        m.condition != m.target,
        f"model.condition={m.condition!r} equals model.target: the condition must be the other "
        "sense or 'none'",
    )
    _fail(m.fusion in FUSIONS, f"model.fusion={m.fusion!r}: choose one of {FUSIONS}")
    _fail(m.fusion_lstm_layers >= 1, "model.fusion_lstm_layers must be >= 1")
    _fail(m.num_kernels >= 1, "model.num_kernels must be >= 1")
    _fail(
        m.kernel_size >= 1 and m.kernel_size % 2 == 1,
        f"model.kernel_size={m.kernel_size}: CDNA kernels need an odd size (centred 'SAME')",
    )
    _fail(m.width > 0, "model.width must be > 0")
    _fail(m.action_dim >= 1, "model.action_dim must be >= 1")
    _fail(m.action_offset in (0, 1), "model.action_offset must be 0 or 1")
    from vtjax.data.pipeline import ACTION_FORMS

    _fail(
        d.action_form in ACTION_FORMS,
        f"data.action_form={d.action_form!r}: choose one of {ACTION_FORMS}",
    )
    _fail(m.cbam_reduction >= 1, "model.cbam_reduction must be >= 1")
    _fail(m.cbam_min_hidden >= 1, "model.cbam_min_hidden must be >= 1")
    for field in CONDITION_FEEDS:
        _fail(
            not getattr(m, field) or m.condition != "none",
            f"model.{field}=true needs a condition sense: set model.condition to the other sense",
        )
    _fail(
        not m.condition_imprint or m.condition in ("tactile", "none"),
        "model.condition_imprint=true reads tactile frames against the no-contact reference: "
        "set model.condition='tactile' or leave it false",
    )
    _fail(m.layer_norm_epsilon > 0, "model.layer_norm_epsilon must be > 0")
    _fail(
        m.compute_dtype in COMPUTE_DTYPES,
        f"model.compute_dtype={m.compute_dtype!r}: choose one of {COMPUTE_DTYPES}",
    )
    _fail(
        m.conv_algorithm in CONV_ALGORITHMS,
        f"model.conv_algorithm={m.conv_algorithm!r}: choose one of {CONV_ALGORITHMS}",
    )
    _fail(
        d.image_size >= min_image_size() and d.image_size % 8 == 0,
        f"data.image_size={d.image_size}: must be a multiple of 8 (three stride-2 encoder stages) "
        f"and at least {min_image_size()} (SSIM's 11x11 window)",
    )
    _fail(d.seq_len >= 2, "data.seq_len must be >= 2 (one input frame and one prediction)")
    _fail(d.stride >= 1, "data.stride must be >= 1")
    _fail(
        len(d.split_ratio) == 3 and all(r >= 0 for r in d.split_ratio) and d.split_ratio[0] > 0,
        f"data.split_ratio={d.split_ratio}: give three non-negative numbers (train, val, test), "
        "train > 0",
    )
    _fail(
        len(d.occlusion_box) in (0, 4),
        f"data.occlusion_box={d.occlusion_box}: give (y0, x0, y1, x1) in fractions, or [] for the "
        "contact box from state.csv",
    )
    if d.occlusion_box:
        y0, x0, y1, x1 = d.occlusion_box
        _fail(
            0 <= y0 < y1 <= 1 and 0 <= x0 < x1 <= 1,
            f"data.occlusion_box={d.occlusion_box}: need 0 <= y0 < y1 <= 1 and 0 <= x0 < x1 <= 1",
        )
    _fail(
        not d.occlude or m.target == "vision" or m.condition == "vision",
        "data.occlude=true occludes vision frames, but the model uses no vision: set "
        "model.target or model.condition to 'vision'",
    )
    _fail(
        d.synthetic_objects in SYNTH_OBJECTS,
        f"data.synthetic_objects={d.synthetic_objects!r}: choose one of {SYNTH_OBJECTS}",
    )
    _fail(
        d.synthetic_framing in SYNTH_FRAMINGS,
        f"data.synthetic_framing={d.synthetic_framing!r}: choose one of {SYNTH_FRAMINGS}",
    )
    _fail(d.synthetic_trials >= 1, "data.synthetic_trials must be >= 1")
    from vtjax.data.pipeline import WINDOW_SELECTIONS

    _fail(
        d.windows in WINDOW_SELECTIONS,
        f"data.windows={d.windows!r}: choose one of {WINDOW_SELECTIONS}",
    )
    _fail(
        0 <= d.change_within < d.seq_len,
        f"data.change_within={d.change_within}: must be in 0..data.seq_len-1 ({d.seq_len - 1})",
    )
    _fail(
        d.change_within == 0 or d.windows != "all",
        f"data.change_within={d.change_within} needs data.windows=before_contact or "
        "before_separation (it places their contact change); set data.change_within=0 for "
        "data.windows=all",
    )
    _fail(t.steps >= 0, "train.steps must be >= 0")
    _fail(t.batch_size >= 1, "train.batch_size must be >= 1")
    _fail(t.learning_rate > 0, "train.learning_rate must be > 0")
    _fail(
        1 <= t.context_frames <= d.seq_len - 1,
        f"train.context_frames={t.context_frames}: must be in 1..data.seq_len-1 ({d.seq_len - 1})",
    )
    _fail(t.schedule in SCHEDULES, f"train.schedule={t.schedule!r}: choose one of {SCHEDULES}")
    _fail(t.schedule_k > 0, "train.schedule_k must be > 0")
    _fail(
        not t.loss_after_context or t.context_frames < d.seq_len - 1,
        "train.loss_after_context=true leaves no predicted frame to score: lower "
        "train.context_frames",
    )
    _fail(t.region_weight >= 0, f"train.region_weight={t.region_weight}: must be >= 0")
    _fail(t.contact_weight >= 0, f"train.contact_weight={t.contact_weight}: must be >= 0")
    _fail(
        not t.freeze_condition_encoder or m.condition != "none",
        "train.freeze_condition_encoder=true freezes the condition encoder, which a model with "
        "model.condition='none' does not have: set model.condition or leave it false",
    )
    _fail(
        t.loss_region in LOSS_REGIONS,
        f"train.loss_region={t.loss_region!r}: choose one of {LOSS_REGIONS}",
    )
    _fail(
        t.loss_region != "box" or (d.occlude and m.target == "vision"),
        "train.loss_region='box' weights the occlusion box of the predicted vision frames: set "
        "data.occlude=true and model.target='vision', or use train.loss_region='moving'",
    )
    for field in ("log_every", "eval_every", "checkpoint_every", "eval_batches", "max_to_keep"):
        _fail(getattr(t, field) >= 1, f"train.{field} must be >= 1")
    _fail(t.devices >= 0, "train.devices must be >= 0 (0 uses every device of the run)")
    _fail(
        isinstance(t.tensorboard, bool) or t.tensorboard == "auto",
        f'train.tensorboard={t.tensorboard!r}: choose true, false or "auto"',
    )
    _fail(e.split in ("train", "val", "test"), f"eval.split={e.split!r}: choose train, val or test")
    _fail(
        1 <= e.context_frames <= d.seq_len - 1,
        f"eval.context_frames={e.context_frames}: must be in 1..data.seq_len-1",
    )
    _fail(e.batch_size >= 1, "eval.batch_size must be >= 1")
    _fail(e.num_samples >= 1, "eval.num_samples must be >= 1")


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Checks `value` against the field type `tp`; tuples come from JSON lists."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        item_type = args[0]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, item_type, where) for v in value)
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args, strict=True))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        number = float(value) if abs(value) < 2**1023 else math.inf
        if not math.isfinite(number):  # JSON's Infinity and NaN, or an integer beyond float
            raise ConfigError(f"{where}: expected a finite number, got {value!r}")
        return number
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, types.UnionType):  # the first member type that takes the value
        for member in typing.get_args(tp):
            try:
                return _coerce(value, member, where)
            except ConfigError:
                continue
        names = " or ".join(_type_name(m) for m in typing.get_args(tp))
        raise ConfigError(f"{where}: expected {names}, got {value!r}")
    raise TypeError(f"unsupported config field type {_type_name(tp)}")


def _section_from_dict(cls: type, values: dict[str, Any], section: str) -> Any:
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise ConfigError(
            f"unknown key(s) {', '.join(f'{section}.{k}' for k in unknown)}; valid keys in "
            f"'{section}': {', '.join(valid)}"
        )
    return cls(**{k: _coerce(v, hints[k], f"{section}.{k}") for k, v in values.items()})


def from_dict(values: dict[str, Any]) -> Config:
    """Builds a Config from nested dicts (missing keys take their defaults)."""
    if not isinstance(values, dict):
        raise ConfigError(f"a config must be a JSON object, got {type(values).__name__}")
    unknown = sorted(set(values) - set(SECTIONS) - {"name"})
    if unknown:
        raise ConfigError(
            f"unknown section(s) {', '.join(unknown)}; valid: {', '.join([*SECTIONS, 'name'])}"
        )
    sections = {}
    for name, cls in SECTIONS.items():
        section = values.get(name, {})
        if not isinstance(section, dict):
            raise ConfigError(f"section '{name}' must be a JSON object")
        sections[name] = _section_from_dict(cls, section, name)
    name = values.get("name", "")
    if not isinstance(name, str):
        raise ConfigError(f"name: expected a string, got {name!r}")
    return Config(**sections, name=name)


# Fields added after runs were saved without them, whose default is not what those runs did:
# a saved config that lacks one reads it as this value (the behaviour before the field existed).
LEGACY_DEFAULTS = {("data", "synthetic_framing"): "wide"}


def from_saved(values: dict[str, Any]) -> Config:
    """`from_dict` for a config a run saved (config.json, checkpoint metadata, a converted
    checkpoint): a field it lacks takes its `LEGACY_DEFAULTS` value where there is one, so an
    older run keeps its data and numbers; other missing fields take their defaults."""
    if not isinstance(values, dict):
        return from_dict(values)
    values = json.loads(json.dumps(values))
    for (section, key), legacy in LEGACY_DEFAULTS.items():
        part = values.setdefault(section, {})
        if isinstance(part, dict):
            part.setdefault(key, legacy)
    return from_dict(values)


def to_dict(config: Config) -> dict[str, Any]:
    """The config as nested JSON-able dicts (tuples become lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    merged = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def resolve_path(name: str | pathlib.Path) -> pathlib.Path:
    """`configs/quickstart`, `configs/quickstart.json` or a bare `quickstart` → the JSON file."""
    path = pathlib.Path(name)
    candidates = [path, path.with_name(path.name + ".json")]
    if len(path.parts) == 1:
        configs_dir = pathlib.Path(__file__).resolve().parent.parent / "configs"
        candidates += [configs_dir / path.name, configs_dir / (path.name + ".json")]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ConfigError(
        f"config file {str(name)!r} not found (tried {', '.join(str(c) for c in candidates)})"
    )


def _load_raw(path: pathlib.Path, seen: tuple[pathlib.Path, ...] = ()) -> dict[str, Any]:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: 'base' files form a cycle")
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ConfigError(
            f"{path}: invalid JSON at line {err.lineno} column {err.colno}: {err.msg}"
        ) from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: a config must be a JSON object")
    base = raw.pop("base", None)
    raw.pop("description", None)
    if base is None:
        return raw
    return _merge(_load_raw(resolve_path(path.parent / base), (*seen, path)), raw)


def parse_override(text: str) -> tuple[str, str, Any]:
    """`section.key=value` → (section, key, value); value is read as JSON, else as a string."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"override {text!r}: write it as section.key=value, e.g. train.steps=100")
    dotted, raw_value = text.split("=", 1)
    section, key = dotted.strip().split(".", 1)
    try:
        value = json.loads(raw_value)
    except json.JSONDecodeError:
        value = raw_value
    return section, key, value


def apply_overrides(values: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Applies `section.key=value` overrides to nested dicts, checking section and key names."""
    values = json.loads(json.dumps(values))
    for text in overrides:
        section, key, value = parse_override(text)
        if section not in SECTIONS:
            raise ConfigError(
                f"override {text!r}: unknown section '{section}'; valid: {', '.join(SECTIONS)}"
            )
        valid = [f.name for f in dataclasses.fields(SECTIONS[section])]
        if key not in valid:
            raise ConfigError(
                f"override {text!r}: unknown key '{section}.{key}'; valid keys in '{section}': "
                f"{', '.join(valid)}"
            )
        values.setdefault(section, {})[key] = value
    return values


def load(name: str | pathlib.Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Loads a config file (with its bases) and applies command-line overrides."""
    path = resolve_path(name)
    raw = _load_raw(path)
    raw.setdefault("name", path.stem)
    try:
        return from_dict(apply_overrides(raw, list(overrides)))
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None


def replace(config: Config, **sections: dict[str, Any]) -> Config:
    """A copy of `config` with some fields changed: `replace(c, train={"steps": 5})`."""
    values = to_dict(config)
    for section, fields in sections.items():
        values[section] = {**values.get(section, {}), **fields}
    return from_dict(values)
