"""Metrics against hand-computed values: flow EPE/NPE/AE, disparity MAE/NPE/RMSE, pooled vs per-frame."""
from __future__ import annotations

import math

import numpy as np
import pytest

from ematch_jax.eval.metrics import (
    DISPARITY_COLUMNS,
    FLOW_COLUMNS,
    MetricAccumulator,
    angular_error_deg,
    disparity_metrics,
    flow_metrics,
    format_table,
)


def _flow_case():
    # one frame, 1 x 4 pixels; the last one is invalid and NaN (must not leak)
    pred = np.array([[[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [np.nan, 7.0]]])
    gt = np.array([[[3.0, 4.0], [0.0, 0.0], [2.5, 0.0], [1.0, 1.0]]])
    valid = np.array([[True, True, True, False]])
    return pred, gt, valid


@pytest.mark.quick
def test_flow_metrics_hand_computed():
    pred, gt, valid = _flow_case()
    m = flow_metrics(pred, gt, valid)
    assert m["EPE"] == pytest.approx((5.0 + 1.0 + 2.5) / 3)
    # strictly greater: the EPE of exactly 1.0 does not count for 1PE
    assert m["1PE"] == pytest.approx(200.0 / 3)
    assert m["2PE"] == pytest.approx(200.0 / 3)
    assert m["3PE"] == pytest.approx(100.0 / 3)
    ae = [
        math.degrees(math.acos(1.0 / math.sqrt(26.0))),  # (0,0,1) vs (3,4,1)
        45.0,  # (1,0,1) vs (0,0,1)
        math.degrees(math.acos(1.0 / math.sqrt(7.25))),  # (0,0,1) vs (2.5,0,1)
    ]
    assert m["AE"] == pytest.approx(sum(ae) / 3)
    assert m["n_valid"] == 3
    assert all(np.isfinite(m[k]) for k in FLOW_COLUMNS)


@pytest.mark.quick
def test_flow_single_frame_and_default_valid():
    pred = np.zeros((2, 2, 2))
    gt = np.ones((2, 2, 2))
    m = flow_metrics(pred, gt)  # no batch axis, all valid
    assert m["EPE"] == pytest.approx(math.sqrt(2))
    assert m["1PE"] == pytest.approx(100.0) and m["2PE"] == 0.0
    assert m["AE"] == pytest.approx(math.degrees(math.acos(1 / math.sqrt(3))))


@pytest.mark.quick
def test_angular_error_small_angles_accurate_in_float32():
    gt = np.array([[10.0, -3.0]], np.float32)
    pred = gt + np.array([[1e-3, 0.0]], np.float32)
    ref = angular_error_deg(pred.astype(np.float64), gt.astype(np.float64))
    assert ref[0] > 0
    import jax.numpy as jnp

    got = np.asarray(angular_error_deg(jnp.asarray(pred), jnp.asarray(gt)))
    assert got[0] == pytest.approx(ref[0], rel=1e-2)
    assert angular_error_deg(gt, gt)[0] == 0.0


@pytest.mark.quick
def test_pooled_differs_from_per_frame():
    # frame 0: one valid pixel with EPE 4; frame 1: three valid pixels with EPE 0; frame 2: none valid
    pred = np.zeros((3, 1, 3, 2))
    gt = np.zeros((3, 1, 3, 2))
    gt[0, 0, 0] = (4.0, 0.0)
    valid = np.array([[[True, False, False]], [[True, True, True]], [[False, False, False]]])
    m = flow_metrics(pred, gt, valid)
    assert m["EPE"] == pytest.approx(1.0)
    assert m["per_frame"]["EPE"] == pytest.approx(2.0)  # frame 2 left out, not counted as 0
    assert m["3PE"] == pytest.approx(25.0) and m["per_frame"]["3PE"] == pytest.approx(50.0)
    np.testing.assert_allclose(m["frame_values"]["EPE"], [4.0, 0.0, 0.0])


@pytest.mark.quick
def test_no_valid_pixel_gives_zero_not_nan():
    m = flow_metrics(np.zeros((1, 2, 2, 2)), np.ones((1, 2, 2, 2)), np.zeros((1, 2, 2), bool))
    assert m["n_valid"] == 0
    assert all(m[k] == 0.0 and m["per_frame"][k] == 0.0 for k in FLOW_COLUMNS)
    d = disparity_metrics(np.ones((1, 2, 2)), np.zeros((1, 2, 2)))
    assert d["n_valid"] == 0 and all(d[k] == 0.0 for k in DISPARITY_COLUMNS)


@pytest.mark.quick
def test_disparity_metrics_hand_computed():
    gt = np.array([[[10.0, 10.0, 10.0, 10.0, 0.0]]])  # last pixel: gt 0 = invalid by DSEC's rule
    pred = np.array([[[10.5, 11.0, 8.5, 13.0, 50.0]]])
    m = disparity_metrics(pred, gt)  # default valid = gt > 0
    assert m["MAE"] == pytest.approx((0.5 + 1.0 + 1.5 + 3.0) / 4)
    assert m["1PE"] == pytest.approx(50.0)  # 1.0 is not > 1
    assert m["2PE"] == pytest.approx(25.0)
    assert m["RMSE"] == pytest.approx(math.sqrt((0.25 + 1.0 + 2.25 + 9.0) / 4))
    # explicit mask wins
    m2 = disparity_metrics(pred, gt, np.array([[[True, False, False, False, False]]]))
    assert m2["MAE"] == pytest.approx(0.5) and m2["RMSE"] == pytest.approx(0.5)


@pytest.mark.quick
def test_jax_jit_matches_numpy():
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    pred = rng.normal(scale=2, size=(2, 4, 6, 2)).astype(np.float32)
    gt = rng.normal(scale=2, size=(2, 4, 6, 2)).astype(np.float32)
    valid = rng.random((2, 4, 6)) < 0.7
    ref = flow_metrics(pred, gt, valid)
    got = jax.jit(flow_metrics)(jnp.asarray(pred), jnp.asarray(gt), jnp.asarray(valid))
    for k in FLOW_COLUMNS:
        assert float(got[k]) == pytest.approx(float(ref[k]), rel=1e-4, abs=1e-4)
        assert float(got["per_frame"][k]) == pytest.approx(float(ref["per_frame"][k]), rel=1e-4, abs=1e-4)
    dp, dg = np.abs(pred[..., 0]), np.abs(gt[..., 0])
    dref = disparity_metrics(dp, dg, valid)
    dgot = jax.jit(disparity_metrics)(jnp.asarray(dp), jnp.asarray(dg), jnp.asarray(valid))
    for k in DISPARITY_COLUMNS:
        assert float(dgot[k]) == pytest.approx(float(dref[k]), rel=1e-4, abs=1e-4)


@pytest.mark.quick
def test_accumulator_per_sequence_and_overall_in_one_pass():
    rng = np.random.default_rng(1)
    pred = rng.normal(size=(5, 3, 4, 2))
    gt = rng.normal(size=(5, 3, 4, 2))
    valid = rng.random((5, 3, 4)) < 0.6
    valid[4] = False  # a frame without ground truth
    seqs = ["a", "a", "b", "b", "b"]
    acc = MetricAccumulator("flow")
    acc.add(pred[:2], gt[:2], valid[:2], sequences=seqs[:2])
    for i in range(2, 5):  # single frames too
        acc.add(pred[i], gt[i], valid[i], sequences=seqs[i], ids=[f"f{i}"])
    s = acc.summary()
    assert len(acc) == 5 and s["columns"] == list(FLOW_COLUMNS)
    allm = flow_metrics(pred, gt, valid)
    for k in FLOW_COLUMNS:
        assert s["overall"]["pooled"][k] == pytest.approx(float(allm[k]))
        assert s["overall"]["per_frame"][k] == pytest.approx(float(allm["per_frame"][k]))
    bm = flow_metrics(pred[2:], gt[2:], valid[2:])
    assert s["sequences"]["b"]["pooled"]["EPE"] == pytest.approx(float(bm["EPE"]))
    assert s["sequences"]["b"]["frames"] == 3 and s["sequences"]["b"]["frames_with_valid"] == 2
    assert s["overall"]["valid_pixels"] == int(valid.sum())
    frames = acc.frames()
    assert frames[4]["id"] == "f4" and frames[4]["EPE"] is None
    assert frames[0]["EPE"] == pytest.approx(float(allm["frame_values"]["EPE"][0]))
    table = format_table(s)
    header = [ln for ln in table.splitlines() if ln.startswith("sequence")][0]
    assert header.split()[2:] == list(FLOW_COLUMNS)  # the paper's column order
    assert "overall" in table


@pytest.mark.quick
def test_accumulator_empty_and_nan():
    acc = MetricAccumulator("disparity")
    acc.add(np.ones((1, 2, 2)), np.zeros((1, 2, 2)), sequences="s")
    s = acc.summary()
    assert s["overall"]["pooled"]["MAE"] is None and s["overall"]["valid_pixels"] == 0
    bad = np.full((1, 2, 2), np.nan)
    with pytest.raises(ValueError, match="NaN"):
        acc.add(bad, np.ones((1, 2, 2)))
    # NaN only at invalid pixels is fine
    acc.add(np.where(np.eye(2, dtype=bool), np.nan, 1.0)[None], np.array([[[0.0, 2.0], [2.0, 0.0]]]))
    assert acc.summary()["overall"]["pooled"]["MAE"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="task"):
        MetricAccumulator("depth")


@pytest.mark.quick
def test_shape_errors():
    with pytest.raises(ValueError, match="does not match"):
        flow_metrics(np.zeros((1, 2, 2, 2)), np.zeros((1, 2, 3, 2)))
    with pytest.raises(ValueError, match="channels"):
        flow_metrics(np.zeros((1, 2, 2, 3)), np.zeros((1, 2, 2, 3)))
    with pytest.raises(ValueError, match="valid mask"):
        disparity_metrics(np.zeros((1, 2, 2)), np.zeros((1, 2, 2)), np.zeros((1, 2, 3), bool))
