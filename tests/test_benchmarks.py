"""The benchmarks' own accounting: `benchmarks/vs_torch.py` counts the convolutions a program
runs, through inner jaxprs and scan bodies, as the program was built to run them."""

from __future__ import annotations

import importlib.util
import pathlib

import jax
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
