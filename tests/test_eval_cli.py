"""The evaluation loop, baselines and the ``eval`` / ``show-voxels`` commands (tiny synthetic data, tiny model)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ematch_jax.cli import main
from ematch_jax.errors import DataError, UserFacingError
from ematch_jax.evaluation import (
    best_constant_disparity,
    constant_disparity_predictor,
    evaluate,
    iterate_predictions,
    zero_flow_predictor,
)
from ematch_jax.metrics import disparity_metrics, flow_metrics


def _flow_items(n_per_seq=3, seqs=("a", "b"), h=8, w=12, seed=0):
    rng = np.random.default_rng(seed)
    items = []
    for s in seqs:
        for i in range(n_per_seq):
            items.append({
                "v0": rng.normal(size=(h, w, 15)).astype(np.float32),
                "v1": rng.normal(size=(h, w, 15)).astype(np.float32),
                "flow": rng.normal(scale=2, size=(h, w, 2)).astype(np.float32),
                "valid": rng.random((h, w)) < 0.6,
                "sequence": s, "index": i, "t_from_us": 1000 * i, "t_to_us": 1000 * i + 100,
            })
    return items


def test_evaluate_matches_metrics_and_batches_within_sequences():
    items = _flow_items()
    seen = []

    def predict(v0, v1):
        seen.append(v0.shape[0])
        return np.asarray(v0[..., :2]) * 0.5  # any deterministic function of the input

    res = evaluate(predict, items, "flow", batch_size=2, progress=False)
    assert seen == [2, 1, 2, 1]  # batches never cross a sequence boundary
    pred = np.stack([it["v0"][..., :2] * 0.5 for it in items])
    gt = np.stack([it["flow"] for it in items])
    valid = np.stack([it["valid"] for it in items])
    ref = flow_metrics(pred, gt, valid)
    for k in ("EPE", "1PE", "2PE", "3PE", "AE"):
        assert res["overall"]["pooled"][k] == pytest.approx(float(ref[k]))
        assert res["overall"]["per_frame"][k] == pytest.approx(float(ref["per_frame"][k]))
    ref_b = flow_metrics(pred[3:], gt[3:], valid[3:])
    assert res["sequences"]["b"]["pooled"]["EPE"] == pytest.approx(float(ref_b["EPE"]))
    assert res["samples"] == 6 and len(res["frames_detail"]) == 6
    assert res["frames_detail"][4]["sequence"] == "b" and res["frames_detail"][4]["id"] == 1
    # max_samples and a callback
    got = []
    res2 = evaluate(predict, items, "flow", max_samples=2, progress=False, callback=lambda i, it, p: got.append(i))
    assert res2["samples"] == 2 and got == [0, 1] and list(res2["sequences"]) == ["a"]


def test_zero_flow_baseline_epe_is_gt_magnitude():
    items = _flow_items(seqs=("a",))
    res = evaluate(zero_flow_predictor(), items, "flow", progress=False)
    mags = np.concatenate([np.linalg.norm(it["flow"], axis=-1)[it["valid"]] for it in items])
    assert res["overall"]["pooled"]["EPE"] == pytest.approx(float(mags.mean()))


def test_constant_disparity_and_its_best_value():
    rng = np.random.default_rng(3)
    items = []
    for i in range(4):
        d = np.round(rng.uniform(1, 30, size=(6, 8)) * 256) / 256  # DSEC-quantised
        d[rng.random((6, 8)) < 0.3] = 0.0
        items.append({"v0": np.zeros((6, 8, 15), np.float32), "v1": np.zeros((6, 8, 15), np.float32),
                      "disparity": d.astype(np.float32), "valid": d > 0, "sequence": "s", "index": i})
    allv = np.concatenate([it["disparity"][it["valid"]] for it in items]).astype(np.float64)
    best = best_constant_disparity(items)
    assert best == pytest.approx(np.sort(allv)[(allv.size - 1) // 2])  # lower median, exact
    res = evaluate(constant_disparity_predictor(best), items, "disparity", progress=False)
    assert res["overall"]["pooled"]["MAE"] == pytest.approx(float(np.abs(allv - best).mean()), rel=1e-6)
    # the median minimises MAE: nudging the constant only makes it worse
    for delta in (-0.5, 0.5):
        worse = evaluate(constant_disparity_predictor(best + delta), items, "disparity", progress=False)
        assert worse["overall"]["pooled"]["MAE"] >= res["overall"]["pooled"]["MAE"]
    ref = disparity_metrics(np.full((4, 6, 8), best), np.stack([it["disparity"] for it in items]))
    assert res["overall"]["pooled"]["RMSE"] == pytest.approx(float(ref["RMSE"]), rel=1e-6)
    with pytest.raises(ValueError):
        constant_disparity_predictor(-1.0)


def test_evaluate_errors():
    items = _flow_items(seqs=("a",), n_per_seq=1)
    no_gt = [{k: v for k, v in items[0].items() if k != "flow"}]
    with pytest.raises(DataError, match="no flow ground truth"):
        evaluate(zero_flow_predictor(), no_gt, "flow", progress=False)
    with pytest.raises(DataError, match="no samples"):
        evaluate(zero_flow_predictor(), [], "flow", progress=False)
    with pytest.raises(UserFacingError, match="shape"):
        list(iterate_predictions(lambda a, b: np.zeros((1, 3, 3)), items, "flow"))
    with pytest.raises(UserFacingError, match="NaN"):
        evaluate(lambda a, b: np.full(a.shape[:3] + (2,), np.nan), items, "flow", progress=False)
    # dict outputs (the Predictor's) are accepted
    res = evaluate(lambda a, b: {"flow": np.zeros(a.shape[:3] + (2,))}, items, "flow", progress=False)
    assert res["samples"] == 1


def test_eval_cli_errors(tmp_path, capsys):
    assert main(["eval", "--data", str(tmp_path / "nope"), "--task", "flow", "--baseline", "zero-flow",
                 "--out", str(tmp_path / "m.json")]) == 1
    assert "not found" in capsys.readouterr().err
    assert main(["eval", "--data", str(tmp_path), "--task", "disparity", "--baseline", "zero-flow",
                 "--out", str(tmp_path / "m.json")]) == 1
    assert "needs --task flow" in capsys.readouterr().err
    assert main(["eval", "--data", str(tmp_path), "--task", "flow", "--out", str(tmp_path / "m.json")]) == 1
    assert "exactly one of --checkpoint" in capsys.readouterr().err
    assert not (tmp_path / "m.json").exists()
