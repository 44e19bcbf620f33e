"""XLA compiler options that vtjax sets itself, in one place, for every function that trains or
evaluates.

Use `compiler.jit(fn, ...)` instead of `jax.jit(fn, ...)` for such functions: it passes
`OPTIONS` as `compiler_options`, so the settings never depend on the user's `XLA_FLAGS`.
`describe()` is what a run records in its metadata. docs/speed.md explains each
option and the measurement behind it.
"""

from __future__ import annotations

from typing import Any

import jax

# Option name -> value, as XLA's `compiler_options` takes them (full enum names, not the short
# forms `XLA_FLAGS` accepts).
OPTIONS: dict[str, str] = {
    # jaxlib 0.10 routes CPU convolutions through YNNPACK fusions by default; this keeps YNNPACK
    # for dots only and runs convolutions on XLA's Eigen kernels, which are faster forward and
    # backward for this model's shapes (docs/speed.md has the measurements).
    "xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_INDIVIDUAL_DOT",
}


def options_for(backend: str | None = None) -> dict[str, str]:
    """The options that apply on `backend` (default: JAX's default backend); CPU-only options
    are left out elsewhere, where XLA would reject them."""
    backend = backend or jax.default_backend()
    return dict(OPTIONS) if backend == "cpu" else {}


class _Jitted:
    """A `jax.jit` function built on first use: the backend (which decides the options) is looked
    up only then, so importing vtjax never initialises JAX's backend before
    `jax.distributed.initialize` can run."""

    def __init__(self, fn, kwargs: dict[str, Any]):
        self._fn, self._kwargs, self._jitted = fn, kwargs, None

    def _get(self):
        if self._jitted is None:
            self._jitted = jax.jit(self._fn, compiler_options=options_for(), **self._kwargs)
        return self._jitted

    def __call__(self, *args, **kwargs):
        return self._get()(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._get(), name)


def jit(fn, **kwargs: Any):
    """`jax.jit(fn, **kwargs)` compiled with the project's options (see `OPTIONS`); `.lower`,
    `.trace` and the other attributes of a jitted function work as usual."""
    return _Jitted(fn, kwargs)


def describe() -> dict[str, Any]:
    """The compiler settings of this process, for a run's metadata."""
    return {
        "backend": jax.default_backend(),
        "jax_version": jax.__version__,
        "compiler_options": options_for(),
    }
