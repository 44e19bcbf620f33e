"""Winograd minimal-filtering convolutions F(m x m, r x r) (Lavin & Gray 2015), stride 1, "SAME".

A direct r x r convolution spends r^2 multiplies per output and channel pair. F(m x m, r x r)
computes an m x m output tile from an (m + r - 1)^2 input tile with (m + r - 1)^2 multiplies:

    Y = A^T [ (G g G^T) * (B^T d B) ] A

per tile d `[a, a]` (a = m + r - 1) and filter g `[r, r]`; summed over input channels, the
products become one matmul per transform point, `[P, tiles, I] x [P, I, O]` with P = a^2.
F(2x2, 5x5) takes 36 multiplies for 4 outputs instead of 100, F(4x4, 3x3) 36 for 16 instead of 144.

The matrices come from Cook-Toom interpolation (`transforms`): evaluating at a - 1 finite points
and at infinity. Larger tiles need more points, which amplifies float32 rounding; docs/speed.md
gives the measured error per tile size. Gradients come from autodiff: everything here is slices,
elementwise sums with constant coefficients and a batched matmul, none of which has the layout
trouble of convolutions inside `lax.scan` (vtjax/model/layers.py), so no custom VJP is needed.
"""

from __future__ import annotations

import fractions
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vtjax.config import CONV_ALGORITHMS

POINTS = (0, 1, -1, fractions.Fraction(1, 2), -2, fractions.Fraction(-1, 2), 2)
"""Finite interpolation points, in the order they are taken: small magnitudes and their
reciprocals keep the transforms well-conditioned (Barabasz et al. 2020)."""


def _evaluation(points, n: int) -> list[list[fractions.Fraction]]:
    """`[len(points) + 1, n]`: row j evaluates a polynomial of n coefficients at points[j]; the
    last row, the point at infinity, takes its leading coefficient."""
    rows = [[fractions.Fraction(p) ** k for k in range(n)] for p in points]
    return rows + [[fractions.Fraction(int(k == n - 1)) for k in range(n)]]


def _inverse(matrix: list[list[fractions.Fraction]]) -> list[list[fractions.Fraction]]:
    """Exact inverse by Gauss-Jordan elimination over the rationals."""
    n = len(matrix)
    identity = [[fractions.Fraction(int(i == j)) for j in range(n)] for i in range(n)]
    work = [list(row) + unit for row, unit in zip(matrix, identity, strict=True)]
    for col in range(n):
        pivot = next(r for r in range(col, n) if work[r][col] != 0)
        work[col], work[pivot] = work[pivot], work[col]
        scale = work[col][col]
        work[col] = [v / scale for v in work[col]]
        for r in range(n):
            if r != col and work[r][col] != 0:
                factor = work[r][col]
                work[r] = [v - factor * p for v, p in zip(work[r], work[col], strict=True)]
    return [row[n:] for row in work]


@functools.cache
def transforms(m: int, r: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A^T `[m, a]`, G `[a, r]`, B^T `[a, a]`), float64, of the 1-D F(m, r) with a = m + r - 1:
    `y = A^T ((G g) * (B^T d))` is the correlation `y[i] = sum_k d[i + k] g[k]` of d `[a]`.

    Derivation: the linear convolution of h `[m]` with g `[r]` is T_g h = C diag(E_r g) E_m h,
    with E_n the evaluation matrix of polynomials of n coefficients at the a points and C = E_a^-1
    the interpolation. The correlation is the transpose, T_g^T d = E_m^T diag(E_r g) C^T d, so
    A^T = E_m^T, G = E_r, B^T = C^T. Each row of B^T is scaled to integers and G's rows by the
    inverse, which leaves the product unchanged and keeps the fractions in the filter transform
    (computed once per step, in float64 here).
    """
    alpha = m + r - 1
    if alpha - 1 > len(POINTS):
        raise ValueError(f"F({m}, {r}) needs {alpha - 1} finite points; POINTS has {len(POINTS)}")
    points = POINTS[: alpha - 1]
    a_t = np.array(_evaluation(points, m), dtype=float).T
    g = _evaluation(points, r)
    b_t = [list(col) for col in zip(*_inverse(_evaluation(points, alpha)), strict=True)]
    for j, row in enumerate(b_t):
        scale = np.lcm.reduce([v.denominator for v in row])
        b_t[j] = [v * scale for v in row]
        g[j] = [v / scale for v in g[j]]
    return a_t, np.array(g, dtype=float), np.array(b_t, dtype=float)


def _combine(coefficients: np.ndarray, pieces: list[jax.Array]) -> list[jax.Array]:
    """`[sum_k coefficients[i, k] pieces[k] for i]`, skipping zero coefficients: with constants
    known at trace time, XLA fuses each sum into one elementwise loop."""
    out = []
    for row in coefficients:
        terms = [float(c) * p if c != 1 else p for c, p in zip(row, pieces, strict=True) if c != 0]
        out.append(functools.reduce(jnp.add, terms))
    return out


def _tiles_transformed(x: jax.Array, b_t: np.ndarray, m: int, axis: int, tiles: int) -> jax.Array:
    """B^T applied along `axis` of x to the `tiles` overlapping windows of a rows, stride m:
    stacks the a transformed row sets on a new leading axis."""
    alpha = b_t.shape[0]
    pieces = [
        jax.lax.slice_in_dim(x, k, k + m * (tiles - 1) + 1, stride=m, axis=axis)
        for k in range(alpha)
    ]
    return jnp.stack(_combine(b_t, pieces))


def filter_transform(w: jax.Array, m: int) -> jax.Array:
    """G g G^T of an HWIO kernel `[r, r, I, O]` -> `[a * a, I, O]` float32, transform points
    (p, q) (row, column) at index q * a + p."""
    r = w.shape[0]
    _, g, _ = transforms(m, r)
    g = jnp.asarray(g, jnp.float32)
    w = w.astype(jnp.float32)
    return jnp.einsum("pa,qb,abio->qpio", g, g, w).reshape(-1, *w.shape[2:])


def conv2d_same(x: jax.Array, w: jax.Array, m: int) -> jax.Array:
    """Stride-1 "SAME" cross-correlation `[B, H, W, I] * [r, r, I, O] -> [B, H, W, O]` (r odd)
    by F(m x m, r x r). Output tiles that overhang H or W are computed on zero padding and
    cropped. Operands share a dtype; the transforms compute in float32 and the matmul in the
    operands' dtype, accumulating and returning float32."""
    r = w.shape[0]
    if w.shape[1] != r or r % 2 == 0:
        raise ValueError(f"Winograd convolution needs a square, odd kernel; got {w.shape[:2]}")
    a_t, _, b_t = transforms(m, r)
    dtype = x.dtype
    x = x.astype(jnp.float32)
    batch, height, width, _ = x.shape
    tiles_h, tiles_w = -(-height // m), -(-width // m)
    pad = r // 2
    # Padded so that the last tile's a = m + r - 1 rows exist: tiles * m + r - 1 in all.
    xp = jnp.pad(
        x,
        (
            (0, 0),
            (pad, tiles_h * m + r - 1 - height - pad),
            (pad, tiles_w * m + r - 1 - width - pad),
            (0, 0),
        ),
    )
    # Transform points (p, q) = (row, column), laid out column-major to match `filter_transform`.
    rows = _tiles_transformed(xp, b_t, m, 1, tiles_h)  # [a(p), B, th, Wp, I]
    points = _tiles_transformed(rows, b_t, m, 3, tiles_w)  # [a(q), a(p), B, th, tw, I]
    alpha = b_t.shape[0]
    v = points.reshape(alpha * alpha, batch * tiles_h * tiles_w, x.shape[-1]).astype(dtype)
    u = filter_transform(w, m).astype(dtype)
    products = jnp.einsum("pti,pio->pto", v, u, preferred_element_type=jnp.float32)
    products = products.reshape(alpha, alpha, batch, tiles_h, tiles_w, -1)
    cols = jnp.stack(_combine(a_t, list(products)))  # [m(j), a(p), B, th, tw, O]
    out = jnp.stack(_combine(a_t, list(jnp.moveaxis(cols, 1, 0))))  # [m(i), m(j), B, th, tw, O]
    out = out.transpose(2, 3, 0, 4, 1, 5).reshape(batch, tiles_h * m, tiles_w * m, -1)
    return out[:, :height, :width]


TILE = 4
"""Output tile m of "winograd" and "auto": F(4x4, 5x5) for the gates. F(2x2, 5x5) does 2.25x the
multiplies of F(4x4, 5x5) and expands the input 9x instead of 4x in its transform; it measured
slower than the direct convolution for every gate shape of the quickstart and 64x64 models."""
AUTO_MIN_SIZE = 16
AUTO_MIN_CHANNELS = 64
"""Smallest height and width, and input channels, at which "auto" picks Winograd. Measured
(docs/speed.md), forward and both gradients: alone, F(4x4, 5x5) took 0.53-0.67x the direct
time on 16x16 and 32x32 maps but 1.6-2.8x on 8x8 ones; in a 14-step `lax.scan` with the
rollout's checkpoint policy, 0.67x and 0.81x with 64 input channels (32x32 and 16x16, batch 8),
but 1.19x and 1.27x with 16 and 32 (16x16, batch 4, the quickstart's gates). The whole 64x64
train step under this rule measured 1.28x the direct one on a heavily loaded machine (3 rounds),
so "auto" is not the default."""


def tile_size(
    algorithm: str, kernel: int, stride: int, height: int, width: int, channels: int, dtype
) -> int | None:
    """The output tile m a "SAME" `kernel x kernel` convolution of an `[B, height, width,
    channels]` input runs with under `algorithm`, or None for the direct convolution. Winograd
    applies to stride 1 and odd kernels of 3 or more; "auto" also needs float32 (bfloat16
    operands would round the transformed values, which the error measurements do not cover),
    maps of at least `AUTO_MIN_SIZE` and `AUTO_MIN_CHANNELS` input channels."""
    if algorithm not in CONV_ALGORITHMS:
        raise ValueError(f"conv algorithm {algorithm!r}: choose one of {CONV_ALGORITHMS}")
    if algorithm == "direct" or stride != 1 or kernel < 3 or kernel % 2 == 0:
        return None
    if algorithm == "winograd":
        return TILE
    small = min(height, width) < AUTO_MIN_SIZE or channels < AUTO_MIN_CHANNELS
    return None if small or jnp.dtype(dtype) != jnp.float32 else TILE


def describe(m: int | None, kernel: int) -> str:
    """ "direct" or "winograd F(4x4,5x5)": what a run's metadata records per convolution."""
    return "direct" if m is None else f"winograd F({m}x{m},{kernel}x{kernel})"
