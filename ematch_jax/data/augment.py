"""Training augmentation of the released EMatch (RAFT-style), as pure NumPy functions.

Per sample, in the release's order of random draws (:func:`sample_params`):
scale ``2^U(-0.2, 0.5)``; with p 0.8 a stretch multiplies x and y by ``2^U(-0.2, 0.2)`` each;
both factors are raised to at least ``(crop + 8) / size`` so that the scaled image covers the crop;
with p 0.8 the spatial transform is applied (otherwise no scaling); horizontal flip p 0.5 (flow
only; the release's disparity draws it with p 0); vertical flip p 0.1; a random crop of
``crop_size`` (padded with zeros / invalid where the image is smaller).

Applied by :func:`apply` in one fused pass: the voxels are resized bilinearly (OpenCV's
``INTER_LINEAR`` with half-pixel centres: source = ``(dst + 0.5) / s - 0.5``, clamped at the
border) and only the cropped window is ever computed. Sparse ground truth is resized RAFT-style:
every valid point is moved to its scaled position (rounded), its value scaled (flow by
``(sx, sy)``, disparity by ``sx``), nothing interpolated across holes. Flips: horizontal negates
``u``; vertical negates ``v``; disparity is unchanged by a vertical flip of both views.

One deliberate difference from the release: it scatters a valid point at pixel ``x`` to
``round(x * s)`` (and drops column / row 0), which is up to half a pixel off the resized voxels for
``s != 1``; here it goes to ``round((x + 0.5) * s - 0.5)``, the same mapping as the voxels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class AugmentConfig:
    """The release's augmentation constants (``datasets/DSEC/DSECSequence_ematch_*.py``)."""

    min_scale: float = -0.2  # log2
    max_scale: float = 0.5  # log2
    spatial_prob: float = 0.8
    stretch_prob: float = 0.8
    max_stretch: float = 0.2  # log2
    hflip_prob: float = 0.5  # flow only
    vflip_prob: float = 0.1
    crop_margin: int = 8  # scale floor: (crop + margin) / size


@dataclass(frozen=True)
class AugmentParams:
    """One sample's transform: input ``(h, w)`` -> scaled ``(sh, sw)`` -> flips -> window of ``crop``
    at ``(y0, x0)`` in the flipped scaled image (negative: zero padding before the image)."""

    in_hw: tuple[int, int]
    scale_x: float = 1.0
    scale_y: float = 1.0
    spatial: bool = False
    hflip: bool = False
    vflip: bool = False
    crop_hw: tuple[int, int] | None = None
    y0: int = 0
    x0: int = 0

    @property
    def scaled_hw(self) -> tuple[int, int]:
        h, w = self.in_hw
        if not self.spatial:
            return h, w
        return int(round(h * self.scale_y)), int(round(w * self.scale_x))

    @property
    def out_hw(self) -> tuple[int, int]:
        return self.crop_hw if self.crop_hw is not None else self.scaled_hw


def _crop_offset(rng: np.random.Generator | None, size: int, crop: int) -> int:
    if size == crop:
        return 0
    if rng is None:  # centred
        return (size - crop) // 2
    if size > crop:
        return int(rng.integers(0, size - crop + 1))
    return -int(rng.integers(0, crop - size + 1))


def sample_params(rng: np.random.Generator, in_hw: tuple[int, int], crop_hw: tuple[int, int] | None,
                  task: str, cfg: AugmentConfig = AugmentConfig()) -> AugmentParams:
    """Draw one sample's :class:`AugmentParams` (``task`` 'flow' or 'disparity')."""
    if task not in ("flow", "disparity"):
        raise ValueError(f"task must be 'flow' or 'disparity', got {task!r}")
    h, w = (int(v) for v in in_hw)
    ch, cw = (h, w) if crop_hw is None else (int(crop_hw[0]), int(crop_hw[1]))
    floor = max((ch + cfg.crop_margin) / h, (cw + cfg.crop_margin) / w)
    scale = 2.0 ** rng.uniform(cfg.min_scale, cfg.max_scale)
    sx = sy = scale
    if rng.random() < cfg.stretch_prob:
        sx *= 2.0 ** rng.uniform(-cfg.max_stretch, cfg.max_stretch)
        sy *= 2.0 ** rng.uniform(-cfg.max_stretch, cfg.max_stretch)
    sx, sy = max(sx, floor), max(sy, floor)
    spatial = bool(rng.random() < cfg.spatial_prob)
    hflip_prob = cfg.hflip_prob if task == "flow" else 0.0
    hflip = bool(rng.random() < hflip_prob)
    vflip = bool(rng.random() < cfg.vflip_prob)
    p = AugmentParams((h, w), float(sx) if spatial else 1.0, float(sy) if spatial else 1.0, spatial,
                      hflip, vflip, (ch, cw))
    sh, sw = p.scaled_hw
    y0 = _crop_offset(rng, sh, ch)
    x0 = _crop_offset(rng, sw, cw)
    return AugmentParams(p.in_hw, p.scale_x, p.scale_y, spatial, hflip, vflip, (ch, cw), y0, x0)


def center_crop_params(in_hw: tuple[int, int], crop_hw: tuple[int, int] | None) -> AugmentParams:
    """No augmentation: just a centred crop (or zero pad) to ``crop_hw`` (``None``: identity)."""
    h, w = (int(v) for v in in_hw)
    if crop_hw is None:
        return AugmentParams((h, w))
    ch, cw = int(crop_hw[0]), int(crop_hw[1])
    return AugmentParams((h, w), crop_hw=(ch, cw), y0=_crop_offset(None, h, ch), x0=_crop_offset(None, w, cw))


def _axis_map(p: AugmentParams, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Per output index along ``axis`` (0 rows, 1 columns): position in the (unflipped) scaled image
    (int) and whether it lies inside it."""
    n_out = p.out_hw[axis]
    n_scaled = p.scaled_hw[axis]
    off = p.y0 if axis == 0 else p.x0
    pos = np.arange(n_out, dtype=np.int64) + off
    flip = p.vflip if axis == 0 else p.hflip
    if flip:
        pos = n_scaled - 1 - pos
    return pos, (pos >= 0) & (pos < n_scaled)


def _source_weights(p: AugmentParams, axis: int):
    """Bilinear source indices ``i0, i1``, weight of ``i1`` and inside-mask per output index."""
    n_in = p.in_hw[axis]
    pos, inside = _axis_map(p, axis)
    if not p.spatial:
        i0 = np.clip(pos, 0, n_in - 1)
        return i0, i0, np.zeros(pos.shape, np.float32), inside
    scale = p.scale_y if axis == 0 else p.scale_x
    src = (pos + 0.5) / scale - 0.5
    src = np.clip(src, 0.0, n_in - 1)
    i0 = np.floor(src).astype(np.int64)
    i1 = np.minimum(i0 + 1, n_in - 1)
    return i0, i1, (src - i0).astype(np.float32), inside


def resample_image(img: np.ndarray, p: AugmentParams) -> np.ndarray:
    """Scale (bilinear), flip and crop ``img (H, W, C)`` (or ``(H, W)``) -> ``p.out_hw (+ (C,))`` float32;
    zeros outside the scaled image."""
    img = np.asarray(img, np.float32)
    if img.shape[:2] != tuple(p.in_hw):
        raise ValueError(f"image is {img.shape[:2]}, parameters were drawn for {p.in_hw}")
    y0, y1, wy, iny = _source_weights(p, 0)
    x0, x1, wx, inx = _source_weights(p, 1)
    extra = (1,) * (img.ndim - 2)
    # columns first restricted to the span that is needed, then rows, then columns
    lo, hi = int(min(x0.min(), x1.min())), int(max(x0.max(), x1.max())) + 1
    sub = img[:, lo:hi]
    rows = sub[y0] + wy.reshape((-1, 1) + extra) * (sub[y1] - sub[y0]) if p.spatial else sub[y0]
    a, b = rows[:, x0 - lo], rows[:, x1 - lo]
    out = a + wx.reshape((1, -1) + extra) * (b - a) if p.spatial else a
    if iny.all() and inx.all():
        return out
    mask = (iny[:, None] & inx[None, :]).reshape(out.shape[:2] + extra)
    return np.where(mask, out, np.float32(0)).astype(np.float32, copy=False)


def resample_sparse(gt: np.ndarray, valid: np.ndarray, p: AugmentParams) -> tuple[np.ndarray, np.ndarray]:
    """RAFT-style sparse transform of ``gt`` -- flow ``(H, W, 2)`` or disparity ``(H, W)`` -- and
    ``valid (H, W)`` -> ``(out_h, out_w, 2)`` / ``(out_h, out_w)`` float32 and bool (see module doc)."""
    gt = np.asarray(gt, np.float32)
    valid = np.asarray(valid)
    if valid.dtype != bool:
        valid = valid >= 0.5
    is_flow = gt.ndim == 3
    if gt.shape[:2] != tuple(p.in_hw) or valid.shape != tuple(p.in_hw) or (is_flow and gt.shape[2] != 2):
        raise ValueError(f"ground truth {gt.shape} / valid {valid.shape} do not match {p.in_hw}")
    ys, xs = np.nonzero(valid)
    vals = gt[ys, xs].astype(np.float32)
    if p.spatial:
        xs = np.rint((xs + 0.5) * p.scale_x - 0.5).astype(np.int64)
        ys = np.rint((ys + 0.5) * p.scale_y - 0.5).astype(np.int64)
        vals = vals * (np.array([p.scale_x, p.scale_y], np.float32) if is_flow else np.float32(p.scale_x))
    sh, sw = p.scaled_hw
    if p.hflip:
        xs = sw - 1 - xs
        if is_flow:
            vals = vals * np.array([-1.0, 1.0], np.float32)
    if p.vflip:
        ys = sh - 1 - ys
        if is_flow:
            vals = vals * np.array([1.0, -1.0], np.float32)
    oh, ow = p.out_hw
    inside = (xs >= 0) & (xs < sw) & (ys >= 0) & (ys < sh)
    xs, ys = xs - p.x0, ys - p.y0
    inside &= (xs >= 0) & (xs < ow) & (ys >= 0) & (ys < oh)
    out = np.zeros((oh, ow, 2) if is_flow else (oh, ow), np.float32)
    out_valid = np.zeros((oh, ow), bool)
    out[ys[inside], xs[inside]] = vals[inside]
    out_valid[ys[inside], xs[inside]] = True
    return out, out_valid


def apply(p: AugmentParams, v0: np.ndarray, v1: np.ndarray, gt: np.ndarray, valid: np.ndarray):
    """Apply ``p`` to a sample: voxels ``v0, v1 (H, W, C)``, ``gt`` flow ``(H, W, 2)`` or disparity
    ``(H, W)``, ``valid (H, W)`` -> the same, transformed (float32, float32, float32, bool)."""
    gt_out, valid_out = resample_sparse(gt, valid, p)
    return resample_image(v0, p), resample_image(v1, p), gt_out, valid_out


def augment_sample(rng: np.random.Generator, v0: np.ndarray, v1: np.ndarray, gt: np.ndarray,
                   valid: np.ndarray, *, task: str, crop_size: tuple[int, int] | None,
                   cfg: AugmentConfig = AugmentConfig()):
    """Draw parameters with ``rng`` and :func:`apply` them; ``crop_size None`` keeps the input size."""
    p = sample_params(rng, v0.shape[:2], crop_size, task, cfg)
    return apply(p, v0, v1, gt, valid)
