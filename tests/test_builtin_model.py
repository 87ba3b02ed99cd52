"""The model shipped with the package (``builtin:synthetic-tiny``): found by name by every command, and
still scoring on the held-out real-structure benchmark what its config says it scored."""
from __future__ import annotations

import numpy as np
import pytest

from ematch_jax.errors import CheckpointError
from ematch_jax.io.model_dir import builtin_models, read_config

NAME = "builtin:synthetic-tiny"
SAMPLES = 3  # per task: the first held-out sequence's first samples


@pytest.mark.quick
def test_unknown_builtin_name_is_a_one_line_error():
    with pytest.raises(CheckpointError, match=r"builtin:nope: no such built-in model \(built in: .*synthetic-tiny"):
        read_config("builtin:nope")


@pytest.mark.quick
def test_shipped_model_records_how_it_was_made_and_what_it_scores():
    assert "synthetic-tiny" in builtin_models()
    cfg, meta = read_config(NAME)
    info = meta["builtin"]
    assert set(cfg.tasks) == {"flow", "disparity"}
    assert any("--recipe synthetic-cpu" in c for c in info["commands"]) and info["data"]["seed"] == 0
    held = info["heldout"]
    assert held["flow_epe"] < held["flow_epe_zero_flow"] and held["disparity_mae"] < held["disparity_mae_best_constant"]
    # per range bucket of the held-out benchmark (absolute ranges), as the README states it: below the best constant
    # disparity in every bucket, below zero flow and Farneback from 2 px of flow up, below SGBM (either search range)
    # in the 0-10 px disparity bucket; not yet below zero flow under 2 px, nor SGBM above 10 px
    assert info["heldout_settings"]["ranges"] == "absolute"
    buckets = info["heldout_buckets"]

    def metric(task, row, bucket):
        (name,) = [n for n in buckets[task] if n == row or (row == "best constant" and n.startswith(row))]
        return buckets[task][name][bucket]["EPE" if task == "flow" else "MAE"]

    assert set(buckets["flow"]["model"]) == {"0-2 px", "2-10 px", "10-40 px"}
    assert set(buckets["disparity"]["model"]) == {"0-10 px", "10-30 px", "30-90 px"}
    for bucket in ("0-10 px", "10-30 px", "30-90 px"):
        assert metric("disparity", "model", bucket) < metric("disparity", "best constant", bucket), bucket
    for bucket in ("2-10 px", "10-40 px"):
        for rival in ("zero flow", "Farneback (event count)"):
            assert metric("flow", "model", bucket) < metric("flow", rival, bucket), (bucket, rival)
    for rival in ("SGBM (event count)", "SGBM (event count, 96 px)"):
        assert metric("disparity", "model", "0-10 px") < metric("disparity", rival, "0-10 px"), rival
    size = sum(f.stat().st_size for f in (__import__("ematch_jax.io.model_dir", fromlist=["x"]).BUILTIN_ROOT
                                           / "synthetic-tiny").rglob("*") if f.is_file())
    assert size < 5e6


@pytest.mark.slow
def test_shipped_model_reproduces_its_heldout_figures(tmp_path):
    """Rebuild the first held-out sequence and score the shipped model on its first samples: the per-sample
    figures must be the ones recorded in its config (float32, plain XLA ops: a few 1e-4 px apart at most)."""
    from ematch_jax.cli import main
    from ematch_jax.eval.heldout import build_heldout, evaluate_heldout, recorded_heldout_settings

    _, meta = read_config(NAME)
    info = meta["builtin"]
    # the benchmark the model was measured on (its recorded settings; records without "ranges" mean synth v2's)
    root = build_heldout(tmp_path / "heldout", recorded_heldout_settings({**info["heldout_settings"], "sequences": 1}))
    doc = evaluate_heldout(root, {"shipped": NAME}, max_samples=SAMPLES, baselines=False)
    for task in ("flow", "disparity"):
        got = np.array(doc["rows"][task][0]["result"]["per_sample"], np.float64)
        want = np.array(info["heldout_per_sample"][task][:SAMPLES], np.float64)
        np.testing.assert_allclose(got, want, rtol=2e-3, atol=2e-3, err_msg=task)
    # and the CLI takes the name wherever it takes --checkpoint
    out = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", NAME, "--data", str(root), "--split", "val", "--task", "flow",
                 "--max-samples", "1", "--out", str(out), "--no-progress", "--ops", "xla"]) == 0
    assert out.is_file()
