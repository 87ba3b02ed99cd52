"""Pixel coordinate grids, bilinear sampling and feature warping (NHWC, coordinates ``(x, y)``).

``bilinear_sample`` reproduces ``torch.nn.functional.grid_sample(img, grid, mode='bilinear',
padding_mode='zeros', align_corners=True)`` where ``grid`` holds pixel coordinates normalised as
``2 x / (W - 1) - 1`` (what the released EMatch's ``bilinear_sample`` / ``bilinear_sampler`` /
``flow_warp`` do): the four integer neighbours ``floor`` and ``floor + 1`` of each sample point are
weighted bilinearly, and a neighbour outside the image contributes zero. We take the pixel
coordinates directly instead of normalising and un-normalising them, which is the same map without
the round-off of the round trip.

Everything here is a pure, differentiable function (gradients w.r.t. the image and the
coordinates), built on one batched gather, and generic in the floating dtype.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["coords_grid", "bilinear_sample", "warp", "disparity_to_displacement"]


def coords_grid(b: int, h: int, w: int, dtype=jnp.float32) -> jax.Array:
    """Pixel coordinates of every pixel.

    Returns ``(b, h, w, 2)`` of ``dtype`` with ``[..., 0] = x`` (column) and ``[..., 1] = y`` (row),
    as the release's ``coords_grid`` (which is ``(B, 2, H, W)`` with channels ``(x, y)``).
    """
    ys, xs = jnp.meshgrid(jnp.arange(h, dtype=dtype), jnp.arange(w, dtype=dtype), indexing="ij")
    grid = jnp.stack([xs, ys], axis=-1)
    return jnp.broadcast_to(grid[None], (b, h, w, 2))


def coordinate_dtype(coords_dtype, data_dtype):
    """Dtype for coordinate arithmetic: at least float32 (bfloat16 cannot even hold 150.5), and
    float64 when either side is float64."""
    return jnp.promote_types(jnp.promote_types(coords_dtype, jnp.float32), data_dtype)


def _corner_taps(coords: jax.Array, height: int, width: int):
    """Flat indices ``(..., 4)`` int32 and weights ``(..., 4)`` of the 4 bilinear neighbours.

    ``coords (..., 2)`` are pixel ``(x, y)``. Corner order nw, ne, sw, se (PyTorch's order); a
    neighbour outside ``[0, width) x [0, height)`` gets weight 0 and a clamped (valid) index.
    """
    x = coords[..., 0]
    y = coords[..., 1]
    x0 = jnp.floor(x)
    y0 = jnp.floor(y)
    x1 = x0 + 1
    y1 = y0 + 1
    # grid_sample's weights: nw = (x_se - x)(y_se - y), ne = (x - x_sw)(y_sw - y), ...
    w_nw = (x1 - x) * (y1 - y)
    w_ne = (x - x0) * (y1 - y)
    w_sw = (x1 - x) * (y - y0)
    w_se = (x - x0) * (y - y0)
    xs = jnp.stack([x0, x1, x0, x1], axis=-1)
    ys = jnp.stack([y0, y0, y1, y1], axis=-1)
    weights = jnp.stack([w_nw, w_ne, w_sw, w_se], axis=-1)
    inside = (xs >= 0) & (xs <= width - 1) & (ys >= 0) & (ys <= height - 1)
    weights = jnp.where(inside, weights, jnp.zeros_like(weights))
    # Clamp before the integer cast so that huge or non-finite coordinates stay harmless.
    xi = jnp.clip(xs, 0, width - 1).astype(jnp.int32)
    yi = jnp.clip(ys, 0, height - 1).astype(jnp.int32)
    return yi * width + xi, weights


def bilinear_sample(img: jax.Array, coords: jax.Array) -> jax.Array:
    """Sample ``img`` bilinearly at pixel coordinates, zeros outside (corner-aligned).

    Args:
      img: ``(B, H, W, C)`` floating.
      coords: ``(B, h, w, 2)`` pixel coordinates ``(x, y)`` into ``img`` (any ``h, w``).

    Coordinates are handled in at least float32 (``coordinate_dtype``), the interpolation in
    ``img``'s dtype.

    Returns:
      ``(B, h, w, C)`` of ``img``'s dtype; equal to ``grid_sample(img, 2 * coords / (size - 1) - 1,
      mode='bilinear', padding_mode='zeros', align_corners=True)``.
    """
    if img.ndim != 4 or coords.ndim != 4 or coords.shape[-1] != 2:
        raise ValueError(f"bilinear_sample: need img (B, H, W, C) and coords (B, h, w, 2), got "
                         f"{img.shape} and {coords.shape}")
    if coords.shape[0] != img.shape[0]:
        raise ValueError(f"bilinear_sample: batch sizes differ, {img.shape} vs {coords.shape}")
    b, height, width, c = img.shape
    _, h, w, _ = coords.shape
    coords = coords.astype(coordinate_dtype(coords.dtype, img.dtype))
    idx, weights = _corner_taps(coords, height, width)            # (B, h, w, 4)
    weights = weights.astype(img.dtype)
    flat = img.reshape(b, height * width, c)
    taps = jax.vmap(lambda im, i: im[i])(flat, idx.reshape(b, h * w * 4))  # (B, h*w*4, C)
    taps = taps.reshape(b, h, w, 4, c)
    # Accumulate in PyTorch's order: nw, ne, sw, se.
    out = taps[..., 0, :] * weights[..., 0:1]
    for k in range(1, 4):
        out = out + taps[..., k, :] * weights[..., k:k + 1]
    return out


def warp(feature: jax.Array, displacement: jax.Array) -> jax.Array:
    """Backward-warp ``feature`` by a per-pixel displacement (the release's ``flow_warp``).

    Args:
      feature: ``(B, H, W, C)``.
      displacement: ``(B, H, W, 2)`` in pixels ``(dx, dy)``.

    Returns:
      ``(B, H, W, C)``: ``feature`` sampled at ``coords_grid + displacement`` (bilinear, zeros
      outside).
    """
    b, h, w, _ = feature.shape
    if displacement.shape != (b, h, w, 2):
        raise ValueError(f"warp: displacement must be {(b, h, w, 2)}, got {displacement.shape}")
    cdt = coordinate_dtype(displacement.dtype, feature.dtype)
    grid = coords_grid(b, h, w, dtype=cdt)
    return bilinear_sample(feature, grid + displacement.astype(cdt))


def disparity_to_displacement(d: jax.Array) -> jax.Array:
    """Displacement of a (positive, leftward) disparity: ``(-d, 0)``.

    Args:
      d: ``(B, H, W)`` or ``(B, H, W, 1)``.

    Returns:
      ``(B, H, W, 2)`` with ``[..., 0] = -d`` and ``[..., 1] = 0``.
    """
    if d.ndim == 4:
        if d.shape[-1] != 1:
            raise ValueError(f"disparity_to_displacement: need (B, H, W) or (B, H, W, 1), got {d.shape}")
        d = d[..., 0]
    return jnp.stack([-d, jnp.zeros_like(d)], axis=-1)
