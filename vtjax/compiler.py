"""XLA compiler options that vtjax sets itself, in one place, for every function that trains or
evaluates.

Use `compiler.jit(fn, ...)` instead of `jax.jit(fn, ...)` for such functions: it passes
`OPTIONS` as `compiler_options`, so the settings never depend on the user's `XLA_FLAGS`.
`describe()` is what a run records in its metadata. docs/speed.md explains each
option and the measurement behind it.

The first such function compiled in a process also turns on JAX's persistent compilation cache
(`cache_dir`), so a program that one run compiled (a train step takes 20-35 s on a 2-core CPU)
loads from disk in the next run, evaluation or suite member with the same shapes and config.
"""

from __future__ import annotations

import os
import pathlib
import warnings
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


CACHE_ENV = "VTJAX_COMPILATION_CACHE"
"""Environment variable: the folder of the compilation cache, or "off" for none."""
CACHE_MAX_BYTES = 4 << 30
"""Size at which JAX's cache starts deleting its least recently used programs."""


def cache_dir(environ: dict[str, str] | None = None) -> str | None:
    """The persistent compilation cache vtjax uses: none when the user turned JAX's cache off
    (`JAX_ENABLE_COMPILATION_CACHE=false` or `jax_enable_compilation_cache` in code), else JAX's
    own `jax_compilation_cache_dir` when the user set one (by `JAX_COMPILATION_CACHE_DIR` or in
    code), else `$VTJAX_COMPILATION_CACHE` ("off": none), else `$XDG_CACHE_HOME/vtjax/xla`
    (default `~/.cache/vtjax/xla`).

    The cache holds executables that JAX loads and runs, so it belongs in a folder only its
    owner can write (JAX's own warning); the default is in the user's home.
    """
    environ = os.environ if environ is None else environ
    if not jax.config.jax_enable_compilation_cache:
        return None
    if jax.config.jax_compilation_cache_dir:
        return jax.config.jax_compilation_cache_dir
    chosen = environ.get(CACHE_ENV, "")
    if chosen.lower() == "off":
        return None
    if chosen:
        return chosen
    home = environ.get("XDG_CACHE_HOME") or str(pathlib.Path.home() / ".cache")
    return str(pathlib.Path(home) / "vtjax" / "xla")


def use_cache() -> str | None:
    """Points JAX's persistent compilation cache at `cache_dir()` and returns it (None: no
    cache, with a warning when the folder cannot be created). JAX opens the cache at the first
    compilation that finds a folder set, so this works until then; vtjax bounds the size only of
    a cache it chose itself."""
    folder = cache_dir()
    if folder and folder != jax.config.jax_compilation_cache_dir:
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as err:
            warnings.warn(
                f"vtjax: cannot create the compilation cache folder {folder} ({err}); compiling "
                f"without it. Set {CACHE_ENV} to a folder you can write, or to off.",
                stacklevel=3,
            )
            return None
        jax.config.update("jax_compilation_cache_dir", folder)
        if jax.config.jax_compilation_cache_max_size == -1:  # JAX's default: unbounded
            jax.config.update("jax_compilation_cache_max_size", CACHE_MAX_BYTES)
    return folder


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
            use_cache()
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
        "compilation_cache": cache_dir() and jax.config.jax_compilation_cache_dir,
    }
