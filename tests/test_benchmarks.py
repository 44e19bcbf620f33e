"""The benchmarks' own accounting: `benchmarks/vs_torch.py` counts the convolutions a program
runs, through inner jaxprs and scan bodies, as the program was built to run them."""

from __future__ import annotations

import importlib.util
import math
import pathlib

import jax
import jax.extend
import jax.numpy as jnp
import pytest
from jax import lax

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _vs_torch():
    spec = importlib.util.spec_from_file_location("vs_torch", ROOT / "benchmarks" / "vs_torch.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _conv(x, w):
    dimensions = ("NHWC", "HWIO", "NHWC")
    return lax.conv_general_dilated(x, w, (1, 1), "SAME", dimension_numbers=dimensions)


def test_convolution_calls_counts_scan_iterations_and_inner_jaxprs():
    """A program built with known counts: conv A once per step of a 5-step scan, conv B twice
    per step inside a nested jit (a second jaxpr level), conv C once outside the scan, and
    conv A's shapes again under a checkpoint outside the scan (same signature, one entry)."""
    vs_torch = _vs_torch()
    w_a, w_b, w_c = jnp.ones((3, 3, 2, 2)), jnp.ones((1, 1, 2, 2)), jnp.ones((5, 5, 2, 4))
    inner = jax.jit(lambda x: _conv(_conv(x, w_b), w_b))

    def program(frames):
        def body(carry, x):
            return carry + inner(_conv(x, w_a)), None

        total, _ = lax.scan(body, jnp.zeros_like(frames[0]), frames)
        return _conv(total, w_c), jax.checkpoint(_conv)(total, w_a)

    jaxpr = jax.make_jaxpr(program)(jnp.ones((5, 1, 8, 8, 2))).jaxpr
    counts = {
        tuple(eqn.invars[1].aval.shape): calls
        for eqn, calls in vs_torch.convolution_calls(jaxpr).values()
    }
    assert counts == {(3, 3, 2, 2): 5 + 1, (1, 1, 2, 2): 10, (5, 5, 2, 4): 1}


def test_convolution_calls_refuses_a_convolution_without_a_static_count():
    vs_torch = _vs_torch()
    w = jnp.ones((3, 3, 2, 2))

    def program(x, flag):
        return lax.cond(flag, lambda x: _conv(x, w), lambda x: x, x)

    jaxpr = jax.make_jaxpr(program)(jnp.ones((1, 8, 8, 2)), True).jaxpr
    with pytest.raises(ValueError, match="inside a cond"):
        vs_torch.convolution_calls(jaxpr)


def _batched_dot_flop(jaxpr) -> float:
    """2 x the multiply-adds of every batched dot_general of a jaxpr (and its inner jaxprs),
    from its operand shapes: batch x rows x contracted (the lhs) times the rhs's free
    dimensions. Unbatched ones (a Winograd filter transform's) are left out."""
    total = 0
    for eqn in jaxpr.eqns:
        if eqn.primitive is lax.dot_general_p and eqn.params["dimension_numbers"][1][0]:
            (_, rhs_contract), (_, rhs_batch) = eqn.params["dimension_numbers"]
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            free = [d for i, d in enumerate(rhs) if i not in (*rhs_contract, *rhs_batch)]
            total += 2 * math.prod(lhs) * math.prod(free)
        for sub in _inner(eqn):
            total += _batched_dot_flop(sub)
    return total


def _inner(eqn):
    for value in eqn.params.values():
        if isinstance(value, jax.extend.core.ClosedJaxpr):
            yield value.jaxpr
        elif isinstance(value, jax.extend.core.Jaxpr):
            yield value


def _layer(lhs, rhs, stride, padding):
    out = jax.eval_shape(
        lambda x, w: lax.conv_general_dilated(
            x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC")
        ),
        jax.ShapeDtypeStruct(lhs, jnp.float32),
        jax.ShapeDtypeStruct(rhs, jnp.float32),
    ).shape
    return {"lhs": list(lhs), "rhs": list(rhs), "out": list(out), "stride": stride,
            "padding": padding}  # fmt: skip


@pytest.mark.parametrize("stride", [1, 2])
def test_direct_convolution_flop_is_xla_count_of_forward_and_both_gradients(stride):
    """Without padding XLA's cost analysis counts every multiply-add of the convolution the
    formula counts; the train step runs the forward, the input and the weight gradient."""
    vs_torch = _vs_torch()
    layer = _layer((2, 11, 9, 3), (3, 3, 3, 5), stride, ((0, 0), (0, 0)))
    x, w = jnp.ones(layer["lhs"]), jnp.ones(layer["rhs"])
    cost = jax.jit(lambda x, w: _conv_with(x, w, stride)).lower(x, w).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    assert vs_torch.convolution_flop(layer, None) == 3 * cost["flops"]


def _conv_with(x, w, stride):
    dimensions = ("NHWC", "HWIO", "NHWC")
    return lax.conv_general_dilated(x, w, (stride, stride), "VALID", dimension_numbers=dimensions)


@pytest.mark.parametrize("m, size", [(2, 7), (4, 9), (4, 4)])
def test_winograd_flop_counts_the_matmuls_winograd_runs(m, size):
    """The count for F(m x m, 5x5) equals the per-point matmuls in the program of
    `winograd.conv2d_same`'s output and both gradients (edge tiles included)."""
    from vtjax.model import winograd

    vs_torch = _vs_torch()
    layer = _layer((2, size, size, 3), (5, 5, 3, 4), 1, ((2, 2), (2, 2)))
    x, w, g = jnp.ones(layer["lhs"]), jnp.ones(layer["rhs"]), jnp.ones(layer["out"])

    def value_and_vjp(x, w, g):
        y, pullback = jax.vjp(lambda a, b: winograd.conv2d_same(a, b, m), x, w)
        return y, *pullback(g)

    jaxpr = jax.make_jaxpr(value_and_vjp)(x, w, g).jaxpr
    assert vs_torch.convolution_flop(layer, m) == _batched_dot_flop(jaxpr)


def test_cpu_description_reads_the_model_and_the_bf16_flags():
    vs_torch = _vs_torch()
    info = "processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu sse avx2 fma\n"
    amx = "model name\t: Intel Xeon\nflags\t: avx2 avx512f avx512_bf16 amx_bf16\n"
    assert vs_torch.cpu_description(info) | {"cores": 0} == {
        "model": "AMD EPYC", "cores": 0, "vector": "AVX2", "bf16": [],
    }  # fmt: skip
    described = vs_torch.cpu_description(amx)
    assert (described["vector"], described["bf16"]) == ("AVX-512", ["avx512_bf16", "amx_bf16"])


def test_layer_convolutions_finds_every_gate_including_the_explicitly_padded_one():
    """The quickstart's fusion gate (a 5x5 kernel on a 4x4 map) is padded explicitly by
    `layers.conv2d` and traced as a VALID convolution of an 8x8 input; `layer_convolutions`
    still takes it for a "SAME" one of the 4x4 map, so it counts the gates that
    `predictor.conv_algorithms` names: all nine under `winograd`, none under `auto`."""
    from vtjax import model as model_lib

    vs_torch = _vs_torch()
    config = vs_torch.case_config("quickstart")
    params = jax.eval_shape(lambda: model_lib.init_params(config, jax.random.key(0)))
    found = vs_torch.layer_convolutions(config, params)
    assert vs_torch.algorithm_choice(config, found, "winograd").endswith("9 of 9 gate convolutions")
    assert vs_torch.algorithm_choice(config, found, "auto").startswith("direct for 0 of 9")
    padded = [f for f in found if f["same_lhs"] and f["same_lhs"] != f["lhs"]]
    assert [(f["lhs"][1:3], f["same_lhs"][1:3]) for f in padded] == [([8, 8], [4, 4])]
