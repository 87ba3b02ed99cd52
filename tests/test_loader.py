"""Augmentation (pure NumPy) and the deterministic, resumable, prefetching loader."""
from __future__ import annotations

import threading

import numpy as np
import pytest

from ematch_jax.data.augment import (AugmentParams, apply, augment_sample, center_crop_params, resample_image,
                                     resample_sparse, sample_params)
from ematch_jax.data.loader import Loader
from ematch_jax.errors import DataError


# ------------------------------------------------------------------------------ references
def _reference_resize(img, sx, sy):
    """Naive per-pixel bilinear resize with half-pixel centres and clamped borders (OpenCV's rule)."""
    h, w = img.shape[:2]
    oh, ow = int(round(h * sy)), int(round(w * sx))
    out = np.zeros((oh, ow) + img.shape[2:], np.float64)
    for i in range(oh):
        fy = min(max((i + 0.5) / sy - 0.5, 0.0), h - 1)
        y0 = int(np.floor(fy))
        y1 = min(y0 + 1, h - 1)
        for j in range(ow):
            fx = min(max((j + 0.5) / sx - 0.5, 0.0), w - 1)
            x0 = int(np.floor(fx))
            x1 = min(x0 + 1, w - 1)
            a, b = fx - x0, fy - y0
            out[i, j] = ((1 - a) * (1 - b) * img[y0, x0] + a * (1 - b) * img[y0, x1]
                         + (1 - a) * b * img[y1, x0] + a * b * img[y1, x1])
    return out


def _reference_transform(img, p: AugmentParams):
    """Resize the whole image, flip, then crop / zero-pad: the unfused order of the release."""
    full = _reference_resize(img, p.scale_x, p.scale_y) if p.spatial else img.astype(np.float64)
    if p.hflip:
        full = full[:, ::-1]
    if p.vflip:
        full = full[::-1]
    ch, cw = p.out_hw
    out = np.zeros((ch, cw) + img.shape[2:])
    for i in range(ch):
        for j in range(cw):
            y, x = i + p.y0, j + p.x0
            if 0 <= y < full.shape[0] and 0 <= x < full.shape[1]:
                out[i, j] = full[y, x]
    return out


@pytest.mark.quick
@pytest.mark.parametrize("p", [
    AugmentParams((20, 28), 1.37, 0.91, True, False, False, (16, 24), 2, 3),
    AugmentParams((20, 28), 0.8, 1.6, True, True, True, (16, 24), 1, 0),
    AugmentParams((20, 28), 1.0, 1.0, False, True, False, (24, 32), -2, -3),  # padding
    AugmentParams((20, 28), 1.3, 1.2, True, False, True, (30, 40), -1, -2),
])
def test_fused_resample_equals_resize_flip_crop(p):
    img = np.random.default_rng(0).standard_normal((20, 28, 3)).astype(np.float32)
    np.testing.assert_allclose(resample_image(img, p), _reference_transform(img, p), atol=1e-5)


@pytest.mark.quick
def test_resize_matches_opencv():
    from conftest import need_cv2

    cv2 = need_cv2()
    img = np.random.default_rng(1).standard_normal((30, 44, 15)).astype(np.float32)
    for sx, sy in ((1.41, 1.12), (0.87, 0.8)):
        p = AugmentParams((30, 44), sx, sy, True)
        ref = cv2.resize(img, None, fx=sx, fy=sy, interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(resample_image(img, p), ref, atol=5e-5)


# ------------------------------------------------------------------------------ sparse truth
@pytest.mark.quick
def test_sparse_points_move_and_scale():
    flow = np.zeros((10, 12, 2), np.float32)
    valid = np.zeros((10, 12), bool)
    flow[4, 5] = (2.0, -1.0)
    valid[4, 5] = True
    p = AugmentParams((10, 12), 1.5, 2.0, True, crop_hw=(20, 18))
    f, v = resample_sparse(flow, valid, p)
    assert v.sum() == 1
    y, x = np.argwhere(v)[0]
    assert (x, y) == (round((5 + 0.5) * 1.5 - 0.5), round((4 + 0.5) * 2.0 - 0.5))
    np.testing.assert_allclose(f[y, x], (3.0, -2.0))
    # disparity scales with x only
    disp = np.zeros((10, 12), np.float32)
    disp[4, 5] = 6.0
    d, dv = resample_sparse(disp, valid, p)
    assert d[y, x] == pytest.approx(9.0) and dv.sum() == 1


@pytest.mark.quick
def test_flip_sign_rules():
    rng = np.random.default_rng(0)
    flow = rng.standard_normal((8, 10, 2)).astype(np.float32)
    valid = rng.random((8, 10)) < 0.5
    h = AugmentParams((8, 10), hflip=True, crop_hw=(8, 10))
    f, v = resample_sparse(flow, valid, h)
    np.testing.assert_array_equal(v, valid[:, ::-1])
    np.testing.assert_allclose(f[v], (flow[:, ::-1] * [-1, 1])[v])
    vf = AugmentParams((8, 10), vflip=True, crop_hw=(8, 10))
    f, v = resample_sparse(flow, valid, vf)
    np.testing.assert_allclose(f[v], (flow[::-1] * [1, -1])[v])
    disp = np.abs(flow[..., 0]) + 1
    d, dv = resample_sparse(disp, valid, vf)
    np.testing.assert_allclose(d[dv], disp[::-1][dv])  # disparity unchanged by a vertical flip
    # the voxels flip with them
    img = rng.standard_normal((8, 10, 3)).astype(np.float32)
    np.testing.assert_array_equal(resample_image(img, h), img[:, ::-1])
    np.testing.assert_array_equal(resample_image(img, vf), img[::-1])


@pytest.mark.quick
def test_param_statistics_and_disparity_never_hflips():
    rng = np.random.default_rng(0)
    flow_p = [sample_params(rng, (120, 160), (64, 96), "flow") for _ in range(3000)]
    disp_p = [sample_params(rng, (120, 160), (64, 96), "disparity") for _ in range(1000)]
    assert abs(np.mean([p.hflip for p in flow_p]) - 0.5) < 0.04
    assert abs(np.mean([p.vflip for p in flow_p]) - 0.1) < 0.02
    assert abs(np.mean([p.spatial for p in flow_p]) - 0.8) < 0.03
    assert not any(p.hflip for p in disp_p) and any(p.vflip for p in disp_p)
    sp = [p for p in flow_p if p.spatial]
    sx = np.array([p.scale_x for p in sp])
    floor = max((64 + 8) / 120, (96 + 8) / 160)
    assert sx.min() >= floor - 1e-12 and sx.max() <= 2 ** 0.7 + 1e-9
    for p in flow_p[:200]:  # crop always inside the scaled image here (scale floor)
        sh, sw = p.scaled_hw
        assert 0 <= p.y0 <= sh - 64 and 0 <= p.x0 <= sw - 96


def _smooth(rng, h, w, c):
    """Smooth random field (sum of a few low-frequency sinusoids) ``(h, w, c)``."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.zeros((h, w, c))
    for k in range(c):
        for _ in range(4):
            fx, fy, ph = rng.uniform(0.05, 0.25), rng.uniform(0.05, 0.25), rng.uniform(0, 6.3)
            out[..., k] += np.sin(fx * xx + fy * yy + ph)
    return out


def _bilinear(img, x, y):
    h, w = img.shape[:2]
    x0 = np.clip(np.floor(x).astype(int), 0, w - 2)
    y0 = np.clip(np.floor(y).astype(int), 0, h - 2)
    a, b = (x - x0)[:, None], (y - y0)[:, None]
    return ((1 - a) * (1 - b) * img[y0, x0] + a * (1 - b) * img[y0, x0 + 1]
            + (1 - a) * b * img[y0 + 1, x0] + a * b * img[y0 + 1, x0 + 1])


@pytest.mark.quick
@pytest.mark.parametrize("task", ["flow", "disparity"])
def test_augmented_truth_stays_consistent_with_voxels(task):
    """Known motion: after any augmentation, warping by the transformed truth still aligns the views."""
    rng = np.random.default_rng(0)
    H, W, big = 48, 64, 16
    field = _smooth(rng, H + 2 * big, W + 2 * big, 3)
    shift = np.array([3.0, -2.0]) if task == "flow" else np.array([5.0, 0.0])
    v0 = field[big:big + H, big:big + W]
    if task == "flow":  # content moves by +shift: v1(x + u) = v0(x)
        v1 = field[big + 2:big + H + 2, big - 3:big + W - 3]
        gt = np.broadcast_to(shift, (H, W, 2)).astype(np.float32)
    else:  # right(x - d) = left(x)
        v1 = field[big:big + H, big + 5:big + W + 5]
        gt = np.full((H, W), 5.0, np.float32)
    valid = np.ones((H, W), bool)
    errs, zero_errs = [], []
    for seed in range(12):
        a0, a1, g, v = augment_sample(np.random.default_rng(seed), v0, v1, gt, valid, task=task, crop_size=(40, 56))
        assert a0.shape == (40, 56, 3) and g.shape[:2] == (40, 56) and v.shape == (40, 56)
        ys, xs = np.nonzero(v)
        disp = g[ys, xs] if task == "flow" else np.stack([-g[ys, xs], np.zeros(len(ys))], -1)
        tx, ty = xs + disp[:, 0], ys + disp[:, 1]
        inside = (tx >= 1) & (tx <= 54) & (ty >= 1) & (ty <= 38) & (xs > 0) & (ys > 0) & (xs < 55) & (ys < 39)
        ref = a0[ys[inside], xs[inside]]
        errs.append(np.abs(_bilinear(a1, tx[inside], ty[inside]) - ref).mean())
        zero_errs.append(np.abs(a1[ys[inside], xs[inside]] - ref).mean())
    assert np.mean(errs) < 0.1 * np.mean(zero_errs)


@pytest.mark.quick
def test_crop_always_applied_with_padding():
    v0 = np.ones((20, 30, 2), np.float32)
    p = center_crop_params((20, 30), (32, 40))
    out, _, g, v = apply(p, v0, v0, np.zeros((20, 30, 2), np.float32), np.ones((20, 30), bool))
    assert out.shape == (32, 40, 2) and v.shape == (32, 40)
    assert out.sum() == 2 * 20 * 30 and v.sum() == 20 * 30
    rng = np.random.default_rng(0)
    for _ in range(20):  # smaller than the crop, scaled or not: always the crop's shape
        a, _, g, v = augment_sample(rng, v0, v0, np.zeros((20, 30, 2), np.float32), np.ones((20, 30), bool),
                                    task="flow", crop_size=(32, 48))
        assert a.shape == (32, 48, 2) and g.shape == (32, 48, 2)


# ------------------------------------------------------------------------------ loader
class FakeDataset:
    """In-memory DSEC-like items; counts reads; item ``i`` is filled from ``i``."""

    def __init__(self, n=10, h=24, w=32, bins=3, task="flow", with_gt=True):
        self.n, self.h, self.w, self.bins, self.task, self.with_gt = n, h, w, bins, task, with_gt
        self.reads = 0
        self.lock = threading.Lock()

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        with self.lock:
            self.reads += 1
        rng = np.random.default_rng(i)
        item = {"v0": rng.standard_normal((self.h, self.w, self.bins)).astype(np.float32) + i,
                "v1": rng.standard_normal((self.h, self.w, self.bins)).astype(np.float32),
                "sequence": f"seq_{i % 2}", "timestamp_us": np.int64(1000 * i)}
        if self.with_gt:
            item["valid"] = rng.random((self.h, self.w)) < 0.7
            item[self.task] = (rng.standard_normal((self.h, self.w, 2)) if self.task == "flow"
                               else rng.random((self.h, self.w)) * 5).astype(np.float32)
        return item


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


@pytest.mark.quick
def test_batches_are_deterministic_and_resumable():
    ds = FakeDataset()
    kw = dict(batch_size=3, task="flow", crop_size=(16, 24), seed=7)
    a, b = Loader(ds, **kw), Loader(ds, num_threads=2, prefetch=3, **kw)
    assert a.steps_per_epoch == 3
    b0 = a.batch(5)
    assert b0["v0"].shape == (3, 16, 24, 3) and b0["v0"].dtype == np.float32
    assert b0["flow"].shape == (3, 16, 24, 2) and b0["valid"].dtype == bool
    assert set(b0) == {"v0", "v1", "flow", "valid"}
    with a, b:
        straight = [batch for _, (_, batch) in zip(range(8), a.iterate())]
        resumed = b.iterate(start_step=4)
        for step in range(4, 8):
            s, batch = next(resumed)
            assert s == step
            _same(batch, straight[step])
        resumed.close()
    _same(Loader(ds, **kw).batch(5), b0)
    other = Loader(ds, batch_size=3, task="flow", crop_size=(16, 24), seed=8).batch(5)
    assert not np.array_equal(other["v0"], b0["v0"])


@pytest.mark.quick
def test_epochs_are_permutations():
    ds = FakeDataset(n=10)
    loader = Loader(ds, batch_size=3, task="flow", seed=1)
    seen = [loader.indices(s) for s in range(loader.steps_per_epoch)]
    first = np.concatenate(seen)
    assert len(set(first.tolist())) == 9  # one epoch: 3 batches of 3 distinct samples (1 dropped)
    nxt = np.concatenate([loader.indices(s) for s in range(3, 6)])
    assert len(set(nxt.tolist())) == 9 and not np.array_equal(first, nxt)
    ordered = Loader(ds, batch_size=4, task="flow", shuffle=False)
    np.testing.assert_array_equal(ordered.indices(0), [0, 1, 2, 3])
    np.testing.assert_array_equal(ordered.indices(2), [0, 1, 2, 3])  # 2 steps per epoch
    tiny = Loader(FakeDataset(n=2), batch_size=3, task="flow", shuffle=False)
    np.testing.assert_array_equal(tiny.indices(0), [0, 1, 0])  # smaller than a batch: wraps


@pytest.mark.quick
def test_no_augment_is_a_centre_crop_of_the_sample():
    ds = FakeDataset(task="disparity")
    loader = Loader(ds, batch_size=2, task="disparity", crop_size=(16, 24), augment=False, shuffle=False)
    b = loader.batch(0)
    item = ds[0]
    np.testing.assert_array_equal(b["v0"][0], item["v0"][4:20, 4:28])
    np.testing.assert_array_equal(b["disparity"][0], np.where(item["valid"], item["disparity"], 0)[4:20, 4:28])
    full = Loader(ds, batch_size=2, task="disparity", augment=False, shuffle=False).batch(1)
    np.testing.assert_array_equal(full["v1"][1], ds[3]["v1"])


@pytest.mark.quick
def test_iterate_epoch_covers_everything_in_order_with_metadata():
    ds = FakeDataset(n=7, with_gt=False)
    loader = Loader(ds, batch_size=3, task="flow", prefetch=2, num_threads=2)
    batches = list(loader.iterate_epoch())
    loader.close()
    assert [len(b["index"]) for b in batches] == [3, 3, 1]
    np.testing.assert_array_equal(np.concatenate([b["index"] for b in batches]), np.arange(7))
    assert list(batches[0]["sequence"]) == ["seq_0", "seq_1", "seq_0"]
    np.testing.assert_array_equal(batches[2]["timestamp_us"], [6000])
    np.testing.assert_array_equal(batches[1]["v0"][0], ds[3]["v0"])
    with pytest.raises(DataError, match="no 'flow'"):
        Loader(ds, batch_size=2, task="flow").batch(0)


@pytest.mark.quick
def test_prefetch_runs_ahead_and_close_stops():
    ds = FakeDataset(n=20)
    loader = Loader(ds, batch_size=2, task="flow", prefetch=4, num_threads=2)
    it = loader.iterate()
    next(it)
    for _ in range(100):  # the workers fill the queue in the background
        if ds.reads >= 8:
            break
        threading.Event().wait(0.01)
    assert ds.reads >= 8
    it.close()
    loader.close()
    loader.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        next(loader.iterate())
    with pytest.raises(ValueError):
        Loader(ds, batch_size=0, task="flow")
    with pytest.raises(DataError, match="empty"):
        Loader(FakeDataset(n=0), batch_size=1, task="flow")
