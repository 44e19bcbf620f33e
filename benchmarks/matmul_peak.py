"""The float32 matmul rate that the benchmarks hold their GFLOP/s against."""

from __future__ import annotations

import time


def matmul_peak_gflops(n: int = 2048, repeats: int = 10) -> float:
    """Best float32 `n x n` matmul rate of jitted JAX (`vtjax.compiler.jit`), GFLOP/s."""
    import jax
    import jax.numpy as jnp

    from vtjax import compiler

    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    f = compiler.jit(lambda x: x @ x)
    f(a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        f(a).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best / 1e9
