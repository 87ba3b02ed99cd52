"""Bilinear resizing and flow upsampling (NHWC), with PyTorch's exact conventions.

Which resize the release uses where:
- FPN top-down path: ``F.upsample(x, size=target, mode='bilinear')``, i.e. ``align_corners=False``
  (half-pixel centres) -> ``resize_bilinear(x, size, align_corners=False)``.
- Scale-0 -> scale-1 flow (``F.interpolate(flow, scale_factor=2, align_corners=True) * 2``) and the
  bilinear training-time predictions (``upsample_flow(..., bilinear=True)``: ``align_corners=True``
  resize times the factor) -> ``upsample_displacement(flow, factor)``.
- The last-scale prediction: RAFT convex upsampling with the learned mask -> ``convex_upsample``.

Resizing is gather-based (two taps per axis, weights computed statically in the array's dtype),
so it involves no matrix multiplication and no TF32 on GPUs.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["resize_bilinear", "upsample_displacement", "convex_upsample"]


def _linear_taps(in_size: int, out_size: int, align_corners: bool, dtype):
    """Static indices ``i0, i1 (out,)`` and weights ``l0, l1 (out,)`` of PyTorch's linear resize.

    Mirrors ATen's ``area_pixel_compute_scale`` / ``area_pixel_compute_source_index`` for an
    explicit output size: corner-aligned ``src = dst (in-1)/(out-1)``, else
    ``src = max(0, (dst + 0.5) in/out - 0.5)``; ``i0 = floor(src)``, ``i1 = min(i0 + 1, in - 1)``,
    ``l1 = src - i0``, ``l0 = 1 - l1`` (computed in ``dtype``, as ATen computes in the op's type).
    """
    t = np.dtype(dtype).type
    dst = np.arange(out_size).astype(dtype)
    if align_corners:
        scale = t(in_size - 1) / t(out_size - 1) if out_size > 1 else t(0)
        src = scale * dst
    else:
        scale = t(in_size) / t(out_size)
        src = np.maximum(scale * (dst + t(0.5)) - t(0.5), t(0))
    i0 = np.minimum(np.floor(src).astype(np.int64), in_size - 1)
    i1 = np.minimum(i0 + 1, in_size - 1)
    l1 = (src - i0.astype(dtype)).astype(dtype)
    l0 = (t(1) - l1).astype(dtype)
    return i0, i1, l0, l1


def resize_bilinear(x: jax.Array, size: tuple[int, int], *, align_corners: bool) -> jax.Array:
    """Bilinear resize, identical to ``F.interpolate(x, size=size, mode='bilinear',
    align_corners=align_corners)`` (no antialias), for up- and down-sampling.

    Args:
      x: ``(B, H, W, C)`` floating.
      size: output ``(h, w)``.
      align_corners: ``True`` maps corner pixel centres onto each other; ``False`` uses half-pixel
        centres (PyTorch's default).

    Returns:
      ``(B, h, w, C)`` of ``x``'s dtype.
    """
    if x.ndim != 4:
        raise ValueError(f"resize_bilinear: need (B, H, W, C), got {x.shape}")
    out_h, out_w = int(size[0]), int(size[1])
    if out_h < 1 or out_w < 1:
        raise ValueError(f"resize_bilinear: bad output size {size}")
    _, in_h, in_w, _ = x.shape
    if (in_h, in_w) == (out_h, out_w):
        return x                                   # both conventions are the identity here
    dtype = np.dtype(x.dtype)
    h0, h1, hl0, hl1 = _linear_taps(in_h, out_h, align_corners, dtype)
    w0, w1, wl0, wl1 = _linear_taps(in_w, out_w, align_corners, dtype)
    # ATen: h0l * (w0l * x[h0, w0] + w1l * x[h0, w1]) + h1l * (w0l * x[h1, w0] + w1l * x[h1, w1])
    wl0 = jnp.asarray(wl0)[None, None, :, None]
    wl1 = jnp.asarray(wl1)[None, None, :, None]
    rows = x[:, :, w0, :] * wl0 + x[:, :, w1, :] * wl1      # (B, H, w, C)
    hl0 = jnp.asarray(hl0)[None, :, None, None]
    hl1 = jnp.asarray(hl1)[None, :, None, None]
    return rows[:, h0] * hl0 + rows[:, h1] * hl1


def upsample_displacement(flow: jax.Array, factor: int) -> jax.Array:
    """Corner-aligned bilinear upsampling of a displacement field, values scaled with it.

    The release's ``F.interpolate(flow, scale_factor=factor, mode='bilinear',
    align_corners=True) * factor`` (its ``upflow`` and ``upsample_flow(..., bilinear=True)``).

    Args:
      flow: ``(B, h, w, D)`` (D = 2 flow, or 1 disparity).
      factor: integer upsampling factor.

    Returns:
      ``(B, h*factor, w*factor, D)``.
    """
    _, h, w, _ = flow.shape
    up = resize_bilinear(flow, (h * factor, w * factor), align_corners=True)
    return up * jnp.asarray(factor, flow.dtype)


def convex_upsample(flow: jax.Array, mask: jax.Array, factor: int) -> jax.Array:
    """RAFT convex upsampling (the release's ``upsample_flow_with_mask``).

    Each output pixel ``(y*f + i, x*f + j)`` is a convex combination, with weights
    ``softmax_k(mask[..., k*f*f + i*f + j])``, of ``f * flow`` at the 3x3 neighbours
    ``k = ky*3 + kx`` of ``(y, x)`` (offsets ``ky - 1, kx - 1``; zeros outside the image).

    Args:
      flow: ``(B, h, w, D)``.
      mask: ``(B, h, w, 9*f*f)`` logits, channel ``k*f*f + i*f + j`` (PyTorch's
        ``mask.view(B, 1, 9, f, f, h, w)``).
      factor: ``f``.

    Returns:
      ``(B, h*f, w*f, D)``.
    """
    b, h, w, d = flow.shape
    f = int(factor)
    if mask.shape != (b, h, w, 9 * f * f):
        raise ValueError(f"convex_upsample: mask must be {(b, h, w, 9 * f * f)} for flow "
                         f"{flow.shape} and factor {f}, got {mask.shape}")
    weights = jax.nn.softmax(mask.astype(flow.dtype).reshape(b, h, w, 9, f, f), axis=3)
    padded = jnp.pad(flow * jnp.asarray(f, flow.dtype), ((0, 0), (1, 1), (1, 1), (0, 0)))
    # Elementwise products accumulated over the 9 neighbours in order (no dot, hence no
    # reduced-precision matmul on GPUs; an explicit sum, which XLA:CPU fuses, unlike a reduce).
    up = None
    for k in range(9):
        ky, kx = divmod(k, 3)
        term = weights[:, :, :, k, :, :, None] * padded[:, ky:ky + h, kx:kx + w, None, None, :]
        up = term if up is None else up + term                       # (B, h, w, f, f, D)
    return up.transpose(0, 1, 3, 2, 4, 5).reshape(b, h * f, w * f, d)
