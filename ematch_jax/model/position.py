"""DETR-style 2-D sine position encoding, as the released EMatch adds it before attention.

For a ``(h, w)`` grid (the release's ``PositionEmbeddingSine(num_pos_feats, normalize=True)``):
``y = (row + 1) / (h + 1e-6) * 2 pi``, ``x = (col + 1) / (w + 1e-6) * 2 pi``,
``dim_t[i] = temperature ** (2 * (i // 2) / F)``, and per axis the features
``[sin(a / dim_t[0]), cos(a / dim_t[1]), sin(a / dim_t[2]), cos(a / dim_t[3]), ...]`` (the sin of the
even and the cos of the odd frequencies, interleaved); channels are ``cat[pos_y, pos_x]``.

``sin_cos`` chooses how the float32 sines and cosines are rounded: :func:`numpy_sin_cos` (the default)
rounds float64 values once (correctly rounded); the release's PyTorch computes them with Intel MKL's
vector math, which ``ematch_jax.kernels.mkl.sin_cos`` calls (bit for bit its tables). The two differ by
one ulp in about 4% of the entries; only float64 parity with the release can tell them apart. The model
takes it from its :class:`~ematch_jax.model.ops.Ops`.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["sine_position_encoding", "add_position", "numpy_sin_cos", "TRIG_MODES"]

TRIG_MODES = ("auto", "mkl", "numpy")


def numpy_sin_cos(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin x, cos x)`` of a float32 array, each correctly rounded from float64 (same shape, float32)."""
    x = np.asarray(x, np.float64)
    return np.sin(x).astype(np.float32), np.cos(x).astype(np.float32)


def _axis_table(n: int, num_pos_feats: int, temperature: float, dtype, sin_cos=numpy_sin_cos) -> np.ndarray:
    """``(n, F)`` NumPy table of one axis, computed at trace time (shapes are static).

    The arguments ``(i + 1) / (n + 1e-6) * 2 pi / dim_t`` are formed with IEEE operations in
    ``dtype`` in the release's order (float32 arithmetic matches PyTorch's bit for bit); ``dim_t`` is
    evaluated in float64 and rounded once to ``dtype`` (PyTorch's float32 ``pow`` is correctly
    rounded here). The sines and cosines: float64 for float64 tables, else ``sin_cos`` (float32). Correctly
    rounded values differ from PyTorch's (CPU) by an ulp in about 4% of the entries, XLA's float32
    ``sin`` in about a quarter, and the random-weight parity fixture amplifies such ulps to ~1e-5 px
    (``tests/test_parity.py``).
    """
    t = np.dtype(dtype).type
    embed = np.arange(1, n + 1, dtype=dtype) / (t(n) + t(1e-6)) * t(2 * math.pi)
    i = np.arange(num_pos_feats, dtype=dtype)
    # ``temperature ** e``: PyTorch's pow is correctly rounded here; NumPy's float32 ``**`` is not
    # (8 of 64 frequencies differ by an ulp), so take it in float64 and round once.
    e = (t(2) * np.floor(i / t(2)) / t(num_pos_feats)).astype(dtype)
    dim_t = (np.float64(temperature) ** e.astype(np.float64)).astype(dtype)
    pos = (embed[:, None] / dim_t).astype(dtype)
    if np.dtype(dtype) == np.float32:
        sin_even, cos_odd = sin_cos(pos[:, 0::2])[0], sin_cos(pos[:, 1::2])[1]
    else:
        pos = pos.astype(np.float64)
        sin_even, cos_odd = np.sin(pos[:, 0::2]), np.cos(pos[:, 1::2])
    # stack((sin(even), cos(odd)), -1).flatten(): sin0, cos1, sin2, cos3, ...
    table = np.stack([sin_even, cos_odd], axis=-1).reshape(n, num_pos_feats)
    return table.astype(dtype)


def sine_position_encoding(h: int, w: int, num_pos_feats: int = 64, temperature: float = 10000,
                           dtype=jnp.float32, sin_cos=numpy_sin_cos) -> jax.Array:
    """Sine position encoding of an ``h x w`` grid (a constant: computed with NumPy when traced).

    Args:
      h, w: grid size.
      num_pos_feats: ``F`` features per axis (even).
      temperature: ``T``.
      dtype: float32 (the release's) or float64 arithmetic; other dtypes are computed in float32
        and cast.
      sin_cos: how float32 sines and cosines are rounded (module docstring).

    Returns:
      ``(h, w, 2 * num_pos_feats)`` of ``dtype``: channels ``[0, F)`` encode the row,
      ``[F, 2F)`` the column.
    """
    if num_pos_feats % 2:
        raise ValueError(f"sine_position_encoding: num_pos_feats must be even, got {num_pos_feats}")
    work = np.float64 if np.dtype(dtype) == np.float64 else np.float32
    pos_y = jnp.asarray(_axis_table(h, num_pos_feats, temperature, work, sin_cos)).astype(dtype)   # (h, F)
    pos_x = jnp.asarray(_axis_table(w, num_pos_feats, temperature, work, sin_cos)).astype(dtype)   # (w, F)
    pos_y = jnp.broadcast_to(pos_y[:, None, :], (h, w, num_pos_feats))
    pos_x = jnp.broadcast_to(pos_x[None, :, :], (h, w, num_pos_feats))
    return jnp.concatenate([pos_y, pos_x], axis=-1)


def add_position(feature: jax.Array, splits: int = 1, temperature: float = 10000, *,
                 encoding_dtype=jnp.float32, sin_cos=numpy_sin_cos) -> jax.Array:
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
      sin_cos: how float32 sines and cosines are rounded (:func:`sine_position_encoding`).

    Returns:
      ``(B, H, W, C)``, same dtype.
    """
    b, h, w, c = feature.shape
    if splits < 1 or h % splits or w % splits:
        raise ValueError(f"add_position: feature {h}x{w} is not divisible into {splits}x{splits} windows")
    pos = sine_position_encoding(h // splits, w // splits, num_pos_feats=c // 2,
                                 temperature=temperature, dtype=encoding_dtype, sin_cos=sin_cos).astype(feature.dtype)
    if splits > 1:
        pos = jnp.tile(pos, (splits, splits, 1))
    return feature + pos[None]
