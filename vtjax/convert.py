"""Checkpoint exchange between vtjax (JAX, NHWC) and `vtjax.model.torch_ref` (PyTorch, NCHW).

    params = vtjax.convert.params_from_torch(torch_model.state_dict(), config)
    torch_model.load_state_dict(vtjax.convert.params_to_torch(params, config))

    python -m vtjax.convert from-torch MODEL.pt --config configs/NAME --workdir DIR
    python -m vtjax.convert to-torch --workdir DIR MODEL.pt

`KEY_MAP` is the whole correspondence: one row per module, with the layout that says how its
arrays are rearranged; the encoders' and the mask decoder's rows come from `vtjax.model.predictor`'s
stage tables (`stage_rows`), so the architecture is written down once. The conversion is a pure
permutation of values, so both directions round-trip bit for bit. Every key the config's model
expects must be present with the right shape and nothing else may be there: otherwise
`KeyMismatchError` names each offending key.

A `.pt` file is either a bare `state_dict` or a dict holding one under "state_dict", optionally
with the vtjax "config", the "action_stats" the model was trained with and the "step"
(`to-torch` writes that form; `Predictor(config).load_state_dict(ckpt["state_dict"])` loads it).
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from vtjax import cli
from vtjax import config as config_lib
from vtjax.config import Config
from vtjax.errors import VtjaxError
from vtjax.model import predictor
from vtjax.run import restore, rundir

CONV = "conv"  # kernel [kh, kw, I, O] <-> weight [O, I, kh, kw]; bias <-> bias
CONV_T = "conv_transpose"  # kernel [kh, kw, I, O] <-> ConvTranspose2d weight [I, O, kh, kw]
LINEAR = "linear"  # kernel [I, O] <-> weight [O, I]
NORM = "norm"  # scale <-> weight, bias <-> bias (both [C])
CDNA = "cdna"  # the CDNA dense layer; see `cdna_kernel_to_torch`
LSTM = "lstm"  # gates (CONV) and norm (NORM)


def stage_rows(jax_module: str, torch_module: str, stages) -> tuple:
    """The KEY_MAP rows of one of `vtjax.model.predictor`'s stage tables: conv stage `encK` is the
    torch module's `convK`, up stage `upK` its `deconvK`, either's LayerNorm its `normK`; ConvLSTM
    stages keep their names; skips have no parameters."""
    rows = []
    for kind, name, _, _, normed in stages:
        if kind == "lstm":
            rows.append((f"{jax_module}/{name}", f"{torch_module}.{name}", LSTM))
        elif kind in ("conv", "up"):
            index = name.removeprefix("enc").removeprefix("up")
            layer, layout = ("conv", CONV) if kind == "conv" else ("deconv", CONV_T)
            rows.append((f"{jax_module}/{name}", f"{torch_module}.{layer}{index}", layout))
            if normed:
                rows.append((f"{jax_module}/{name}_norm", f"{torch_module}.norm{index}", NORM))
    return tuple(rows)


# fmt: off
KEY_MAP = (
    # JAX module                       PyTorch module                      layout
    *stage_rows("target_encoder", "target_encoder", predictor.TARGET_ENCODER),
    *stage_rows("condition_encoder", "condition_encoder", predictor.CONDITION_ENCODER),
    ("fusion/conv",                    "fusion.conv",                      CONV),
    # n = 1, 2, ... in JAX; nn.ModuleList counts from i = n - 1 = 0.
    ("fusion/lstm{n}",                 "fusion.lstms.{i}",                 LSTM),
    ("fusion/cbam/channel_mlp1",       "fusion.cbam.channel_gate.mlp.0",   LINEAR),
    ("fusion/cbam/channel_mlp2",       "fusion.cbam.channel_gate.mlp.2",   LINEAR),
    ("fusion/cbam/spatial",            "fusion.cbam.spatial_gate.conv",    CONV),
    ("bottleneck",                     "bottleneck",                       CONV),
    ("cdna_kernels",                   "cdna_fc",                          CDNA),
    *stage_rows("mask_decoder", "mask_decoder", predictor.MASK_DECODER),
    ("mask_decoder/logits",            "mask_decoder.masks",               CONV),
    ("mask_decoder/image",             "mask_decoder.image",               CONV),
    ("contact_head",                   "contact_head",                     LINEAR),
)
# fmt: on

# Leaf names of each layout: (JAX, PyTorch).
LEAVES = {
    CONV: (("kernel", "weight"), ("bias", "bias")),
    CONV_T: (("kernel", "weight"), ("bias", "bias")),
    LINEAR: (("kernel", "weight"), ("bias", "bias")),
    CDNA: (("kernel", "weight"), ("bias", "bias")),
    NORM: (("scale", "weight"), ("bias", "bias")),
}


class ConversionError(VtjaxError, ValueError):
    """A file that cannot be converted; the message names it and the fix."""


class KeyMismatchError(ConversionError):
    """The parameters do not fit the config's model; lists every missing, unexpected and
    wrongly shaped key."""

    def __init__(self, what: str, missing, unexpected, wrong_shape):
        self.missing, self.unexpected, self.wrong_shape = missing, unexpected, wrong_shape
        lines = [f"{what} do not match the model of this config:"]
        lines += [f"  missing: {key}" for key in missing]
        lines += [f"  unexpected: {key}" for key in unexpected]
        lines += [
            f"  wrong shape: {key} is {got}, expected {want}" for key, got, want in wrong_shape
        ]
        if unexpected and all(key.startswith("module.") for key in unexpected):
            lines.append("  (keys start with 'module.': unwrap the DataParallel model first)")
        super().__init__("\n".join(lines))


# --------------------------------------------------------------------------------------------
# Array layouts


def cdna_kernel_to_torch(kernel, side: int, k: int, n: int):
    """JAX `[side*side*C, k*k*N]` -> torch `[N*k*k, C*side*side]`.

    JAX flattens the bottleneck NHWC (rows y, x, c) and reads the output as `[k, k, N]` (kernel
    index fastest); torch flattens NCHW (c, y, x) and views the output as `[N, k, k]`.
    """
    c = kernel.shape[0] // side**2
    kernel = kernel.reshape(side, side, c, k, k, n).transpose(5, 3, 4, 2, 0, 1)
    return kernel.reshape(n * k * k, c * side * side)


def cdna_kernel_from_torch(weight, side: int, k: int, n: int):
    """Inverse of `cdna_kernel_to_torch`."""
    c = weight.shape[1] // side**2
    weight = weight.reshape(n, k, k, c, side, side).transpose(4, 5, 3, 1, 2, 0)
    return weight.reshape(side * side * c, k * k * n)


def cdna_bias_to_torch(bias, side: int, k: int, n: int):
    """JAX `[k*k*N]` (kernel index fastest) -> torch `[N*k*k]`."""
    return bias.reshape(k, k, n).transpose(2, 0, 1).reshape(n * k * k)


def cdna_bias_from_torch(bias, side: int, k: int, n: int):
    """Inverse of `cdna_bias_to_torch`."""
    return bias.reshape(n, k, k).transpose(1, 2, 0).reshape(k * k * n)


def _dims(config: Config) -> tuple[int, int, int]:
    """(bottleneck side, CDNA kernel size, number of kernels): what the CDNA layout needs."""
    return config.data.image_size // 8, config.model.kernel_size, config.model.num_kernels


# (layout, JAX leaf) -> function(array, dims) giving the other framework's array; leaves not
# listed (biases, norm scales) are the same in both. They work on numpy and jnp arrays alike.
TO_TORCH = {
    (CONV, "kernel"): lambda a, dims: a.transpose(3, 2, 0, 1),
    (CONV_T, "kernel"): lambda a, dims: a.transpose(2, 3, 0, 1),
    (LINEAR, "kernel"): lambda a, dims: a.T,
    (CDNA, "kernel"): lambda a, dims: cdna_kernel_to_torch(a, *dims),
    (CDNA, "bias"): lambda a, dims: cdna_bias_to_torch(a, *dims),
}
FROM_TORCH = {
    (CONV, "kernel"): lambda a, dims: a.transpose(2, 3, 1, 0),
    (CONV_T, "kernel"): lambda a, dims: a.transpose(2, 3, 0, 1),
    (LINEAR, "kernel"): lambda a, dims: a.T,
    (CDNA, "kernel"): lambda a, dims: cdna_kernel_from_torch(a, *dims),
    (CDNA, "bias"): lambda a, dims: cdna_bias_from_torch(a, *dims),
}


def _same(array, dims):
    return array


# --------------------------------------------------------------------------------------------
# The key map of one config


def _rows(config: Config):
    """KEY_MAP with the fusion ConvLSTM rows expanded and LSTM rows split into gates and norm."""
    for jax_module, torch_module, layout in KEY_MAP:
        if "{n}" in jax_module:
            names = [
                (jax_module.format(n=n), torch_module.format(i=n - 1))
                for n in range(1, config.model.fusion_lstm_layers + 1)
            ]
        else:
            names = [(jax_module, torch_module)]
        for jax_name, torch_name in names:
            if layout == LSTM:
                yield f"{jax_name}/gates", f"{torch_name}.gates", CONV
                yield f"{jax_name}/norm", f"{torch_name}.norm", NORM
            else:
                yield jax_name, torch_name, layout


def expected_shapes(config: Config) -> dict[str, tuple[int, ...]]:
    """`{"target_encoder/enc0/kernel": (5, 5, 3, 32), ...}`: the JAX parameters of `config`."""
    return {path: shape for path, _, _, _, shape in key_map(config)}


@functools.cache
def key_map(config: Config) -> tuple[tuple[str, str, str, str, tuple[int, ...]], ...]:
    """(JAX path, PyTorch key, layout, JAX leaf name, JAX shape) for every parameter of
    `config`'s model, in KEY_MAP order."""
    shapes = jax.eval_shape(lambda key: predictor.init_params(config, key), jax.random.key(0))
    jax_shapes = {
        path: tuple(leaf.shape)
        for path, leaf in traverse_util.flatten_dict(shapes, sep="/").items()
    }
    entries = []
    for jax_module, torch_module, layout in _rows(config):
        for jax_leaf, torch_leaf in LEAVES[layout]:
            path = f"{jax_module}/{jax_leaf}"
            if path in jax_shapes:  # modules of other ablations, and biases before a norm
                key = f"{torch_module}.{torch_leaf}"
                entries.append((path, key, layout, jax_leaf, jax_shapes[path]))
    uncovered = sorted(set(jax_shapes) - {entry[0] for entry in entries})
    if uncovered:
        raise AssertionError(f"KEY_MAP has no row for {', '.join(uncovered)}")
    return tuple(entries)


def expected_torch_shapes(config: Config) -> dict[str, tuple[int, ...]]:
    """`{"target_encoder.conv0.weight": (32, 3, 5, 5), ...}` for `torch_ref.Predictor(config)`."""
    dims = _dims(config)
    out = {}
    for _, key, layout, leaf, shape in key_map(config):
        convert = TO_TORCH.get((layout, leaf), _same)
        spec = jax.ShapeDtypeStruct(shape, jnp.float32)
        out[key] = tuple(jax.eval_shape(lambda a, f=convert: f(a, dims), spec).shape)
    return out


def _check(what: str, got: dict, want: dict) -> None:
    """Raises KeyMismatchError unless `got` has exactly the keys and shapes of `want`."""
    missing = [key for key in want if key not in got]
    unexpected = sorted(key for key in got if key not in want)
    wrong = [
        (key, tuple(got[key].shape), want[key])
        for key in want
        if key in got and tuple(got[key].shape) != want[key]
    ]
    if missing or unexpected or wrong:
        raise KeyMismatchError(what, missing, unexpected, wrong)


def _as_numpy(value) -> np.ndarray:
    """A torch tensor (any device or float dtype) or array as float32 numpy."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().float().numpy()
    return np.asarray(value, np.float32)


def params_from_torch(state_dict, config: Config) -> dict:
    """A `torch_ref.Predictor(config)` state_dict -> vtjax params (nested dict of jnp arrays).

    Raises KeyMismatchError listing every missing, unexpected or wrongly shaped key.
    """
    _check("PyTorch state_dict keys", state_dict, expected_torch_shapes(config))
    dims = _dims(config)
    flat = {
        path: jnp.asarray(FROM_TORCH.get((layout, leaf), _same)(_as_numpy(state_dict[key]), dims))
        for path, key, layout, leaf, _ in key_map(config)
    }
    return traverse_util.unflatten_dict(flat, sep="/")


def params_to_torch(params: dict, config: Config) -> dict:
    """vtjax params -> a state_dict for `torch_ref.Predictor(config).load_state_dict`.

    Raises KeyMismatchError listing every missing, unexpected or wrongly shaped parameter.
    """
    import torch

    flat = traverse_util.flatten_dict(params, sep="/")
    _check("vtjax parameters", flat, expected_shapes(config))
    dims = _dims(config)
    # np.array copies: torch wants a writable, contiguous buffer of its own.
    return {
        key: torch.from_numpy(
            np.array(TO_TORCH.get((layout, leaf), _same)(_as_numpy(flat[path]), dims))
        )
        for path, key, layout, leaf, _ in key_map(config)
    }


# --------------------------------------------------------------------------------------------
# Run directories


def read_torch_checkpoint(path: str | pathlib.Path) -> tuple[dict, dict]:
    """(state_dict, extras) of a `.pt` file; extras may hold "config", "action_stats", "step"."""
    import torch

    if not pathlib.Path(path).is_file():
        raise ConversionError(f"{path}: no such file; pass the .pt file to convert")
    loaded = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(loaded, dict) and isinstance(loaded.get("state_dict"), dict):
        return loaded["state_dict"], {k: v for k, v in loaded.items() if k != "state_dict"}
    if isinstance(loaded, dict) and all(hasattr(v, "detach") for v in loaded.values()):
        return loaded, {}
    raise ConversionError(
        f"{path}: expected a state_dict, or a dict with a 'state_dict' entry; got a "
        f"{type(loaded).__name__}"
    )


def write_run(
    workdir: str | pathlib.Path,
    config: Config,
    params: dict,
    *,
    step: int = 0,
    action_stats: dict | None = None,
    source: str = "",
    overwrite: bool = False,
) -> pathlib.Path:
    """Writes `params` as the latest checkpoint of a new vtjax run directory.

    The layout is the one `vtjax.run` opens (config.json, Orbax checkpoint with the
    resolved config, splits and action statistics), so `evaluate.py` scores it and `train.py`
    fine-tunes it (with a fresh Adam state). `action_stats` are those the model was trained with;
    without them they are fitted on the train split, as a new training run would.
    """
    from vtjax import data
    from vtjax.run import state as state_lib

    stats = None if action_stats is None else data.ActionStats.from_dict(action_stats)
    if stats is None:
        print("no action statistics in the checkpoint: fitting them on the train split")
    with restore.open_run(config, workdir, overwrite=overwrite, stats=stats) as run:
        if run.restored is not None:
            raise rundir.RunDirError(
                f"{run.workdir} already holds a trained run (step {run.restored.step}): choose "
                "another --workdir, or pass --overwrite to move it aside"
            )
        state = state_lib.init_state(config, params, step)
        meta = rundir.run_meta(config, run.data, step, None, state.rng, None, None)
        run.checkpoints.save("latest", step, state, {**meta, "converted_from": source})
        return run.workdir


def from_torch(args: argparse.Namespace) -> None:
    state_dict, extras = read_torch_checkpoint(args.model)
    if args.config:
        config = config_lib.load(args.config, args.set)
    elif "config" in extras:
        config = config_lib.from_saved(config_lib.apply_overrides(extras["config"], args.set))
    else:
        raise config_lib.ConfigError(f"{args.model} carries no vtjax config: pass --config")
    params = params_from_torch(state_dict, config)
    write_run(
        args.workdir,
        config,
        params,
        step=int(extras.get("step", 0)),
        action_stats=extras.get("action_stats"),
        source=str(pathlib.Path(args.model).resolve()),
        overwrite=args.overwrite,
    )
    print(f"wrote {args.workdir}: python evaluate.py --workdir {args.workdir}")


def to_torch(args: argparse.Namespace) -> None:
    import torch

    params, config, meta, kind = restore.restore_best(args.workdir, args.kind)
    checkpoint = {
        "state_dict": params_to_torch(params, config),
        "config": config_lib.to_dict(config),
        "action_stats": meta["action_stats"],
        "step": int(meta["step"]),
    }
    torch.save(checkpoint, args.model)
    print(f"wrote {args.model} from the {kind} checkpoint (step {meta['step']}) of {args.workdir}")


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m vtjax.convert",
        description="Convert between PyTorch (vtjax.model.torch_ref) checkpoints and vtjax runs.",
    )
    commands = parser.add_subparsers(dest="command", required=True)
    up = commands.add_parser("from-torch", help="a .pt state_dict -> a vtjax run directory")
    up.add_argument("model", help="the .pt file")
    up.add_argument("--config", help="config file (default: the one stored in the .pt file)")
    up.add_argument("--set", action="append", default=[], help="override, e.g. data.root=DIR")
    up.add_argument("--workdir", required=True, help="run directory to create")
    up.add_argument("--overwrite", action="store_true", help="move an existing DIR aside")
    down = commands.add_parser("to-torch", help="a vtjax run directory -> a .pt file")
    down.add_argument("--workdir", required=True, help="run directory written by train.py")
    down.add_argument("--kind", choices=("best", "latest"), help="default: best, else latest")
    down.add_argument("model", help="the .pt file to write")
    return parser.parse_args(argv)


@cli.command
def main(argv: list[str] | None = None) -> int:
    args = parse(sys.argv[1:] if argv is None else argv)
    (from_torch if args.command == "from-torch" else to_torch)(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
