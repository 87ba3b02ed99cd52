"""The experiment scripts: baselines' event images and OpenCV matchers, and each study end to end at a
minuscule budget on tiny synthetic data."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

EXP = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXP))

import baselines  # noqa: E402

HAVE_CV2 = importlib.util.find_spec("cv2") is not None
needs_cv2 = pytest.mark.skipif(not HAVE_CV2, reason="OpenCV baselines need cv2 (pip install -e '.[experiments]')")


def _sparse_voxels(rng, h, w, bins=15, density=0.1):
    return ((rng.random((h, w, bins)) < density) * rng.normal(0, 1, (h, w, bins))).astype(np.float32)


def test_event_images():
    v = np.zeros((2, 3, 4), np.float32)
    v[0, 0, 1] = -2.0
    v[0, 0, 3] = 1.0
    v[1, 2, 0] = 0.5
    np.testing.assert_allclose(baselines.event_count_image(v), [[3, 0, 0], [0, 0, 0.5]])
    ts = baselines.time_surface(v, tau_bins=2.0)
    np.testing.assert_allclose(ts, [[1.0, 0, 0], [0, 0, np.exp(-1.5)]], rtol=1e-6)
    u8 = baselines.to_uint8(np.array([[0.0, 1.0], [2.0, 4.0]]), percentile=100)
    assert u8.dtype == np.uint8 and u8.tolist() == [[0, 64], [128, 255]]
    assert baselines.to_uint8(np.zeros((2, 2))).max() == 0


def test_fill_invalid_rows():
    d = np.array([[0, 5, 0, 7, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], np.float32)
    valid = d > 0
    out = baselines.fill_invalid_rows(d, valid)
    np.testing.assert_allclose(out, [[5, 5, 5, 7, 7], [5, 5, 5, 5, 5], [1, 1, 1, 1, 1]])


@needs_cv2
def test_opencv_baselines_recover_known_shifts():
    rng = np.random.default_rng(0)
    h, w = 64, 96
    big = _sparse_voxels(rng, h + 20, w + 20)
    left, right = big[:h, 10:10 + w], big[:h, 15:15 + w]  # right view sees x - 5: disparity 5
    for rep in ("event count", "time surface"):
        d = baselines.sgbm_disparity(rep)(left[None], right[None])[0]
        assert d.shape == (h, w) and np.all(np.isfinite(d))
        assert np.mean(np.abs(d[:, 20:] - 5) < 1) > 0.9
    v0, v1 = big[10:10 + h, 10:10 + w], big[8:8 + h, 7:7 + w]  # content moves by (+3, +2)
    for fn in (baselines.dis_flow("event count"), baselines.farneback_flow("event count")):
        f = fn(v0[None], v1[None])[0]
        assert f.shape == (h, w, 2)
        np.testing.assert_allclose(np.median(f[10:-10, 10:-10], axis=(0, 1)), [3, 2], atol=0.3)
