"""Flow across a whole recording: feature reuse gives the network's own numbers, sizes that are not multiples
of 32 go in and come out unchanged, and ``predict --recording`` writes flows, scores, pictures and a video."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ematch_jax.cli import main

W, H = 346, 260  # a DAVIS346: not a multiple of 32


def moving_bar_events(seconds: float = 0.75, speed_px_s: float = 40.0, seed: int = 0) -> dict:
    """Events of a vertical bar's two edges moving right at ``speed_px_s`` over a ``W x H`` sensor."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, int(seconds * 1e6), 60_000))
    edge = rng.integers(0, 2, t.size)  # leading (ON) or trailing (OFF) edge
    x = np.clip(np.round(60 + speed_px_s * t / 1e6 + 12 * (1 - edge) + rng.normal(0, 0.4, t.size)), 0, W - 1)
    y = rng.integers(0, H, t.size)
    return {"t": t.astype(np.int64), "x": x.astype(np.int64), "y": y.astype(np.int64), "p": edge.astype(np.int8)}


def test_feature_reuse_equals_the_whole_network(tiny_model_dir, cached_predictors):
    """Each window encoded once and paired (batch 3 over 7 windows, lag 2, partial last batch) gives the flows
    of the whole network run on each pair, at 346x260 (padded to the stride and cropped back)."""
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.eval.stream import StreamPredictor, WindowGrid

    predictor = Predictor.from_checkpoint(tiny_model_dir)
    grid = WindowGrid(0, 80_000, 20_000, 10_000)  # 7 windows of 20 ms every 10 ms: 5 pairs
    assert (grid.num_windows, grid.lag, grid.num_pairs) == (7, 2, 5)
    rng = np.random.default_rng(1)
    vox = [rng.normal(size=(H, W, predictor.cfg.bins)).astype(np.float32) for _ in range(grid.num_windows)]
    windows = [({"j": j}, v) for j, v in enumerate(vox)]
    frames = list(StreamPredictor(predictor, batch=3).run(grid, windows))
    again = list(StreamPredictor(predictor, batch=3, reuse=False).run(grid, windows))
    assert [f.index for f in frames] == [0, 1, 2, 3, 4] and [f.events["j"] for f in frames] == [0, 1, 2, 3, 4]
    assert [(f.t_from_us, f.t_to_us) for f in frames] == [(20_000 + 10_000 * j, 40_000 + 10_000 * j) for j in range(5)]
    ref = predictor(np.stack(vox[:3]), np.stack(vox[2:5]), task="flow")["flow"]  # pairs 0-2 through Predictor
    for k, (f, g) in enumerate(zip(frames, again)):
        assert f.flow.shape == (H, W, 2)
        np.testing.assert_allclose(f.flow, g.flow, atol=2e-4, rtol=0)
        if k < 3:
            np.testing.assert_allclose(f.flow, ref[k], atol=2e-4, rtol=0)
            np.testing.assert_array_equal(g.flow, ref[k])
    with pytest.raises(Exception, match="whole multiple of --every"):
        WindowGrid(0, 10, 30_000, 20_000)


def test_predict_recording_cli(tiny_model_dir, cached_predictors, tmp_path, capsys):
    """346x260 in, 346x260 out: flow.h5 with one flow per window pair, scores, frames, a video, summary.json."""
    import h5py

    rec = tmp_path / "bar.npz"
    np.savez(rec, **moving_bar_events())
    out = tmp_path / "out"
    assert main(["predict", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--recording", str(rec),
                 "--sensor-size", f"{W}x{H}", "--dt", "100ms", "--every", "50ms", "--t0", "0", "--t1", "500000",
                 "--batch-size", "3", "--out", str(out), "--no-progress"]) == 0
    assert "7 flows of 346x260" in capsys.readouterr().out  # 9 windows of 100 ms every 50 ms in [0, 500 ms)
    with h5py.File(out / "flow.h5") as f:
        assert f["flow"].shape == (7, H, W, 2) and f["flow"].dtype == np.float32
        assert np.isfinite(f["flow"][()]).all()
        t_from, t_to = f["t_from_us"][()], f["t_to_us"][()]
        assert np.all(np.diff(t_from) == 50_000) and np.all(t_to - t_from == 100_000)
        assert np.isfinite(f["flow_warp_score"][()]).all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 7 and summary["sensor_size"] == [W, H] and summary["feature_reuse"] is True
    assert summary["flow_warp_score"]["frames_scored"] == 7
    assert len(list((out / "frames").glob("*.png"))) == 7
    video = out / ("flow.mp4" if summary["outputs"]["video"].endswith(".mp4") else "flow.gif")
    assert video.is_file() and video.stat().st_size > 1000
    assert not list(out.glob(".*tmp*"))
    # bad inputs: one line each
    assert main(["predict", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--recording", str(rec),
                 "--dt", "100ms", "--every", "30ms", "--out", str(out)]) == 1
    assert "must be a whole multiple of --every" in capsys.readouterr().err
    assert main(["predict", "--checkpoint", str(tiny_model_dir), "--task", "flow", "--recording", str(rec),
                 "--dt", "fast", "--out", str(out)]) == 1
    assert "--dt 'fast': expected a duration" in capsys.readouterr().err
