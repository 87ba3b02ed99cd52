"""DETR-style 2-D sine position encoding, as the released EMatch adds it before attention.

For a ``(h, w)`` grid (the release's ``PositionEmbeddingSine(num_pos_feats, normalize=True)``):
``y = (row + 1) / (h + 1e-6) * 2 pi``, ``x = (col + 1) / (w + 1e-6) * 2 pi``,
``dim_t[i] = temperature ** (2 * (i // 2) / F)``, and per axis the features
``[sin(a / dim_t[0]), cos(a / dim_t[1]), sin(a / dim_t[2]), cos(a / dim_t[3]), ...]`` (the sin of the
even and the cos of the odd frequencies, interleaved); channels are ``cat[pos_y, pos_x]``.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

__all__ = ["sine_position_encoding", "add_position"]


def sine_position_encoding(h: int, w: int, num_pos_feats: int = 64, temperature: float = 10000,
                           dtype=jnp.float32) -> jax.Array:
    """Sine position encoding of an ``h x w`` grid.

    Returns ``(h, w, 2 * num_pos_feats)`` of ``dtype``: channels ``[0, F)`` encode the row,
    ``[F, 2F)`` the column (``F = num_pos_feats``, even).
    """
    if num_pos_feats % 2:
        raise ValueError(f"sine_position_encoding: num_pos_feats must be even, got {num_pos_feats}")
    eps = 1e-6
    scale = 2 * math.pi
    y_embed = jnp.arange(1, h + 1, dtype=dtype) / (jnp.asarray(h, dtype) + eps) * scale   # (h,)
    x_embed = jnp.arange(1, w + 1, dtype=dtype) / (jnp.asarray(w, dtype) + eps) * scale   # (w,)
    dim_t = jnp.arange(num_pos_feats, dtype=dtype)
    dim_t = jnp.asarray(temperature, dtype) ** (2 * (dim_t // 2) / num_pos_feats)

    def encode(embed):                                   # (n,) -> (n, F)
        pos = embed[:, None] / dim_t
        # stack((sin(even), cos(odd)), -1).flatten(): sin0, cos1, sin2, cos3, ...
        return jnp.stack([jnp.sin(pos[:, 0::2]), jnp.cos(pos[:, 1::2])], axis=-1).reshape(
            embed.shape[0], num_pos_feats)

    pos_y = jnp.broadcast_to(encode(y_embed)[:, None, :], (h, w, num_pos_feats))
    pos_x = jnp.broadcast_to(encode(x_embed)[None, :, :], (h, w, num_pos_feats))
    return jnp.concatenate([pos_y, pos_x], axis=-1)


def add_position(feature: jax.Array, splits: int = 1, temperature: float = 10000, *,
                 encoding_dtype=jnp.float32) -> jax.Array:
    """Add the sine encoding to ``feature``, per window when ``splits > 1`` (the release's
    ``feature_add_position`` for one of its two features: it adds the same encoding to both).

    Args:
      feature: ``(B, H, W, C)``, ``C`` even; with ``splits > 1``, ``H`` and ``W`` divisible by
        ``splits``.
      splits: the image is cut into ``splits x splits`` windows of ``(H/splits, W/splits)``; the
        encoding of one window is added inside every window.
      encoding_dtype: dtype the encoding is computed in before it is cast to ``feature.dtype``.
        The release computes it in float32 even when run in float64 (its ``cumsum`` pins
        float32), so float32 (the default) is what reproduces a float64 run of the release.

    Returns:
      ``(B, H, W, C)``, same dtype.
    """
    b, h, w, c = feature.shape
    if splits < 1 or h % splits or w % splits:
        raise ValueError(f"add_position: feature {h}x{w} is not divisible into {splits}x{splits} windows")
    pos = sine_position_encoding(h // splits, w // splits, num_pos_feats=c // 2,
                                 temperature=temperature, dtype=encoding_dtype).astype(feature.dtype)
    if splits > 1:
        pos = jnp.tile(pos, (splits, splits, 1))
    return feature + pos[None]
