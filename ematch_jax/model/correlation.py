"""The refinement's local correlation lookup, computed on the fly (NHWC).

The release builds the all-pairs volume ``corr[p, q] = f0(p) . f1(q) / sqrt(C)`` (``CorrBlock``
with one level; its ``sqrt(C)`` is computed in float32 even in a float64 run, and so is ours)
and samples, for every pixel ``p``, the ``(2r+1)^2`` points ``coords(p) + (i - r, j - r)`` of its
slice bilinearly (corner-aligned, zeros outside); channel ``i*(2r+1) + j`` has the x offset
``i - r`` (outer) and the y offset ``j - r`` (inner).

All taps of a pixel share one fractional part, so the lookup needs only the correlations with the
``(2r+2)^2`` integer neighbours ``(floor(x) - r + a, floor(y) - r + b)``, combined with the 4
bilinear weights, which is exactly how the release's bilinear sampling of the volume combines
them. The ``(HW)^2`` volume is never built: memory is ``O(B H W (2r+2)^2)`` plus, depending on
``method``, a bounded number of gathered feature maps.

The integer correlations are a loop of gathers here (``method``); a faster form plugs in as
``window_dots`` (``ematch_jax.kernels.correlation`` on CPUs).

``all_pairs_correlation`` and ``lookup_from_volume`` are naive references (the release's
algorithm, quadratic memory) for tests on tiny shapes only.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ematch_jax.model.warp import bilinear_sample, coordinate_dtype

__all__ = ["local_correlation_lookup", "all_pairs_correlation", "lookup_from_volume", "release_scale", "METHODS"]

METHODS = ("taps", "rows")


def release_scale(c: int, dtype) -> jax.Array:
    """The release's ``CorrBlock`` divisor ``torch.sqrt(torch.tensor(C).float())``: sqrt(C)
    rounded to float32 (also in a float64 run), as a ``dtype`` scalar."""
    return jnp.asarray(np.sqrt(np.float32(c)), dtype)


def _integer_correlations(f0, f1, x0, y0, radius: int, method: str, unroll: int = 1, window_dots=None):
    """``c[..., a, b] = f0(p) . f1(x0 - r + a, y0 - r + b) / sqrt(C)`` (0 outside the image).

    ``f0, f1 (B, H, W, C)``, ``x0, y0 (B, H, W)`` integer-valued floats. Returns
    ``(B, H, W, 2r+2, 2r+2)`` (a = x index, b = y index).
    """
    b, h, w, c = f1.shape
    r = radius
    n = 2 * r + 2
    pad = n                                     # every clamped position of a window lands in zeros
    fp = jnp.pad(f1, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    hp, wp = h + 2 * pad, w + 2 * pad
    # Clamp the window origin so that windows entirely outside stay entirely in the zero border.
    ox = jnp.clip(x0, -(r + 2), w + r).astype(jnp.int32) - r + pad      # padded x of a = 0
    oy = jnp.clip(y0, -(r + 2), h + r).astype(jnp.int32) - r + pad
    scale = release_scale(c, f0.dtype)

    # Flat 2-D gathers (batch folded into the row index): XLA compiles these far better than
    # batched gathers, notably on CPU.
    flat = fp.reshape(b * hp * wp, c)
    q = f0.reshape(b * h * w, c)
    base = (jnp.arange(b, dtype=jnp.int32)[:, None, None] * (hp * wp) + oy * wp + ox).reshape(-1)
    # A sequential loop (lax.map) over the offsets keeps one gathered block alive at a time (XLA
    # would otherwise schedule all gathers first), and jax.checkpoint makes the backward pass
    # recompute each block instead of saving it: memory stays O(one block) in training too.
    if window_dots is not None:
        # out[p, a, b] = q[p] . flat[base[p] + b * wp + a]: every pixel's (2r+2)^2 window in one call
        corr = window_dots(q, flat, base, wp, n)                                            # (BHW, a, b)
    elif method == "rows":
        # One step per x offset a: gather the 2r+2 taps below it, contract with f0 (block: 2r+2
        # feature maps).
        dy = jnp.arange(n, dtype=jnp.int32) * wp

        @jax.checkpoint
        def column(a):                                                     # -> (BHW, 2r+2)
            taps = flat[(base + a)[:, None] + dy]                          # (BHW, 2r+2, C)
            return jnp.einsum("pc,pnc->pn", q, taps, precision=jax.lax.Precision.HIGHEST)

        corr = jnp.moveaxis(jax.lax.map(column, jnp.arange(n, dtype=jnp.int32)), 0, 1)  # (BHW, a, b)
    elif method == "taps":
        # One step per integer neighbour (block: one feature map).
        @jax.checkpoint
        def tap(ab):                                                       # -> (BHW,)
            return jnp.einsum("pc,pc->p", q, flat[base + ab[1] * wp + ab[0]],
                              precision=jax.lax.Precision.HIGHEST)

        grid = jnp.stack(jnp.meshgrid(jnp.arange(n, dtype=jnp.int32), jnp.arange(n, dtype=jnp.int32),
                                      indexing="ij"), axis=-1).reshape(n * n, 2)   # (a, b), b inner
        _, corr = jax.lax.scan(lambda carry, ab: (carry, tap(ab)), None, grid, unroll=unroll)
        corr = jnp.moveaxis(corr, 0, 1).reshape(-1, n, n)                         # (BHW, a, b)
    else:
        raise ValueError(f"local_correlation_lookup: unknown method {method!r}; choose one of {METHODS}")
    return corr.reshape(b, h, w, n, n) / scale


def local_correlation_lookup(f0: jax.Array, f1: jax.Array, coords: jax.Array, radius: int = 4,
                             *, method: str = "taps", unroll: int = 1, window_dots=None) -> jax.Array:
    """Bilinear lookup of the all-pairs correlation around ``coords``, without building it.

    Args:
      f0: ``(B, H, W, C)`` reference feature.
      f1: ``(B, H, W, C)`` target feature.
      coords: ``(B, H, W, 2)`` pixel coordinates ``(x, y)`` into ``f1`` (``coords0 + flow``).
      radius: ``r``; ``(2r+1)^2`` channels (81 for the release's r = 4).
      method: ``'taps'`` (default: a loop over the (2r+2)^2 integer neighbours, one gathered feature
        map at a time) or ``'rows'`` (a loop over the 2r+2 x offsets, 2r+2 taps per step); the same
        numbers up to summation order, different speed and memory.
      unroll: ``'taps'`` only: taps per loop trip (``lax.scan(unroll=...)``); more trips cost
        loop overhead on GPUs, more taps per trip cost memory (one feature map each).
      window_dots: instead of ``method``, ``window_dots(q (P, C), flat (R, C), base (P,) int32, wp, n) ->
        (P, n, n)`` with ``out[p, a, b] = q[p] . flat[base[p] + b * wp + a]`` (a faster form).

    Returns:
      ``(B, H, W, (2r+1)^2)``; channel ``i*(2r+1) + j`` is the volume ``f0 . f1 / sqrt(C)`` sampled
      at ``(x + i - r, y + j - r)`` (bilinear, corner-aligned, zeros outside).
    """
    if f0.ndim != 4 or f0.shape != f1.shape:
        raise ValueError(f"local_correlation_lookup: need f0 and f1 of the same shape (B, H, W, C), "
                         f"got {f0.shape} and {f1.shape}")
    if coords.shape != f0.shape[:3] + (2,):
        raise ValueError(f"local_correlation_lookup: coords must be {f0.shape[:3] + (2,)}, got {coords.shape}")
    r = int(radius)
    if r < 0:
        raise ValueError(f"local_correlation_lookup: radius must be >= 0, got {radius}")
    if window_dots is None and method not in METHODS:
        raise ValueError(f"local_correlation_lookup: unknown method {method!r}; choose one of {METHODS}")
    coords = coords.astype(coordinate_dtype(coords.dtype, f0.dtype))   # at least float32
    x = coords[..., 0]
    y = coords[..., 1]
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    corr = _integer_correlations(f0, f1, jax.lax.stop_gradient(x0), jax.lax.stop_gradient(y0), r, method,
                                 unroll, window_dots)
    # grid_sample's weights for the sample at (x + i - r, y + j - r), the same for every (i, j).
    x1 = x0 + 1
    y1 = y0 + 1
    dt = f0.dtype
    w_nw = ((x1 - x) * (y1 - y)).astype(dt)[..., None, None]
    w_ne = ((x - x0) * (y1 - y)).astype(dt)[..., None, None]
    w_sw = ((x1 - x) * (y - y0)).astype(dt)[..., None, None]
    w_se = ((x - x0) * (y - y0)).astype(dt)[..., None, None]
    k = 2 * r + 1
    out = (corr[..., :k, :k] * w_nw + corr[..., 1:, :k] * w_ne
           + corr[..., :k, 1:] * w_sw + corr[..., 1:, 1:] * w_se)          # (B, H, W, i, j)
    return out.reshape(out.shape[:3] + (k * k,))


def all_pairs_correlation(f0: jax.Array, f1: jax.Array) -> jax.Array:
    """Naive all-pairs volume ``f0(p) . f1(q) / sqrt(C)``, ``(B, H, W, C) x2 -> (B, H, W, H, W)``.

    Quadratic memory: a reference for tests on tiny shapes only.
    """
    c = f0.shape[-1]
    return jnp.einsum("bhwc,buvc->bhwuv", f0, f1,
                      precision=jax.lax.Precision.HIGHEST) / release_scale(c, f0.dtype)


def lookup_from_volume(volume: jax.Array, coords: jax.Array, radius: int = 4) -> jax.Array:
    """The release's lookup in a precomputed volume (``CorrBlock`` with one level), reference only.

    Args:
      volume: ``(B, H, W, H2, W2)`` from ``all_pairs_correlation``.
      coords: ``(B, H, W, 2)`` pixel ``(x, y)`` into the ``(H2, W2)`` target grid.
      radius: ``r``.

    Returns:
      ``(B, H, W, (2r+1)^2)``, channel ``i*(2r+1) + j`` sampled at ``(x + i - r, y + j - r)``.
    """
    b, h, w, h2, w2 = volume.shape
    r = int(radius)
    k = 2 * r + 1
    d = jnp.arange(-r, r + 1, dtype=volume.dtype)
    di, dj = jnp.meshgrid(d, d, indexing="ij")                 # di: x offset (outer), dj: y offset
    delta = jnp.stack([di, dj], axis=-1)                       # (k, k, 2) as (dx, dy)
    pts = coords.reshape(b * h * w, 1, 1, 2).astype(volume.dtype) + delta[None]
    sampled = bilinear_sample(volume.reshape(b * h * w, h2, w2, 1), pts)   # (BHW, k, k, 1)
    return sampled.reshape(b, h, w, k * k)
