"""Losses: the release's numbers on the official fixture, masking rules, empty batches."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ematch_jax.train.losses import LOSSES, get_loss, l1_sequence_loss, l2_sequence_loss, smooth_l1_sequence_loss


def _nhwc_flow(x):  # (..., 2, H, W) -> (..., H, W, 2)
    return np.moveaxis(x, -3, -1)


@pytest.mark.parametrize("suffix", ["", "_f64"])
def test_release_losses_match_fixture(parity_npz, suffix):
    d = parity_npz
    dtype = np.float64 if suffix else np.float32
    with jax.enable_x64(bool(suffix)):
        fl, faux = l1_sequence_loss(_nhwc_flow(d["flow_train_preds" + suffix]), _nhwc_flow(d["gt_flow"]).astype(dtype), d["valid"], gamma=0.8)
        dl, _ = smooth_l1_sequence_loss(d["disp_train_preds" + suffix], d["gt_disp"].astype(dtype), d["valid"], gamma=0.8)
        assert fl.dtype == dtype
        np.testing.assert_allclose(float(fl), float(d["flow_loss" + suffix]), rtol=1e-5)
        np.testing.assert_allclose(float(dl), float(d["disp_loss" + suffix]), rtol=1e-5)
    # training EPE of the last prediction, checked by hand
    last = _nhwc_flow(d["flow_train_preds"][-1]).astype(np.float64)
    gt = _nhwc_flow(d["gt_flow"]).astype(np.float64)
    m = (d["valid"] >= 0.5) & (np.linalg.norm(gt, axis=-1) < 400)
    np.testing.assert_allclose(float(faux["epe"]), np.linalg.norm(last - gt, axis=-1)[m].mean(), rtol=1e-5)


def test_masking_rules_by_hand():
    rng = np.random.default_rng(0)
    preds = rng.normal(size=(3, 2, 4, 5, 2)).astype(np.float32)
    gt = rng.normal(size=(2, 4, 5, 2)).astype(np.float32)
    gt[0, 0, 0] = [500.0, 0.0]  # too large: excluded
    gt[1, 2, 3] = [np.nan, np.nan]  # garbage at an invalid pixel
    valid = rng.random((2, 4, 5)) > 0.3
    valid[1, 2, 3] = False
    m = valid & (np.linalg.norm(np.nan_to_num(gt), axis=-1) < 400)
    w = [0.8**2, 0.8, 1.0]
    diff = np.abs(preds - np.nan_to_num(gt)[None]) * m[None, ..., None]
    want_l1 = sum(w[i] * diff[i].mean() for i in range(3))
    epe = np.linalg.norm(preds - np.nan_to_num(gt)[None], axis=-1)
    want_l2 = sum(w[i] * epe[i][m].mean() for i in range(3))
    l1, aux = l1_sequence_loss(preds, gt, valid)
    l2, _ = l2_sequence_loss(preds, gt, valid)
    np.testing.assert_allclose(float(l1), want_l1, rtol=1e-5)
    np.testing.assert_allclose(float(l2), want_l2, rtol=1e-5)
    np.testing.assert_allclose(float(aux["3px"]), (epe[-1][m] > 3).mean(), rtol=1e-6)
    # disparity: smooth L1 with beta 1 over masked pixels, gt < 400
    dp = rng.normal(scale=2.0, size=(2, 2, 4, 5)).astype(np.float32)
    dg = np.abs(rng.normal(scale=2.0, size=(2, 4, 5))).astype(np.float32)
    dg[0, 1, 1] = 450.0
    md = valid & (dg < 400)
    a = np.abs(dp - dg[None])
    sl1 = np.where(a < 1, 0.5 * a * a, a - 0.5)
    want = 0.8 * sl1[0][md].mean() + sl1[1][md].mean()
    np.testing.assert_allclose(float(smooth_l1_sequence_loss(dp, dg, valid)[0]), want, rtol=1e-5)


@pytest.mark.parametrize("name", sorted(LOSSES))
@pytest.mark.parametrize("task", ["flow", "disparity"])
def test_no_valid_pixel_gives_zero_loss_and_finite_grad(name, task):
    shape = (2, 2, 8, 8, 2) if task == "flow" else (2, 2, 8, 8)
    preds = jnp.ones(shape)
    gt = jnp.zeros(shape[1:])
    valid = jnp.zeros((2, 8, 8), bool)
    fn = LOSSES[name]
    (loss, aux), g = jax.value_and_grad(lambda p: fn(p, gt, valid), has_aux=True)(preds)
    assert float(loss) == 0.0
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.abs(g).sum()) == 0.0
    assert all(np.isfinite(float(v)) for v in aux.values())
    # and exact predictions give a finite gradient too (EPE's sqrt at 0)
    g2 = jax.grad(lambda p: fn(p, gt, jnp.ones((2, 8, 8), bool))[0])(jnp.zeros(shape))
    assert np.all(np.isfinite(np.asarray(g2)))


@pytest.mark.quick
def test_registry_and_defaults():
    assert get_loss(None, "flow") is l1_sequence_loss
    assert get_loss("default", "disparity") is smooth_l1_sequence_loss
    assert get_loss("epe", "flow") is l2_sequence_loss
    custom = lambda *a, **k: (0.0, {})  # noqa: E731
    assert get_loss(custom, "flow") is custom
    with pytest.raises(ValueError, match="unknown loss"):
        get_loss("huber", "flow")
    with pytest.raises(ValueError, match="must be"):
        l1_sequence_loss(jnp.zeros((2, 4, 4)), jnp.zeros((4, 4)), jnp.zeros((4,)))
