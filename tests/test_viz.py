"""Pictures: the Middlebury colour wheel, colour maps, voxel pictures and panel PNGs."""
from __future__ import annotations

import numpy as np
import png
import pytest

from ematch_jax.eval import viz


def _read_png(path):
    w, h, rows, info = png.Reader(filename=str(path)).asRGBA8()
    return np.vstack([np.asarray(r, np.uint8) for r in rows]).reshape(h, w, 4)


@pytest.mark.quick
def test_colorwheel_segments():
    wheel = viz.make_colorwheel()
    assert wheel.shape == (55, 3)
    np.testing.assert_array_equal(wheel[0], [255, 0, 0])  # red
    np.testing.assert_array_equal(wheel[15], [255, 255, 0])  # yellow starts YG
    np.testing.assert_array_equal(wheel[21], [0, 255, 0])  # green starts GC
    np.testing.assert_array_equal(wheel[25], [0, 255, 255])  # cyan starts CB
    np.testing.assert_array_equal(wheel[36], [0, 0, 255])  # blue starts BM
    np.testing.assert_array_equal(wheel[49], [255, 0, 255])  # magenta starts MR
    assert wheel.min() >= 0 and wheel.max() <= 255


@pytest.mark.quick
def test_flow_to_rgb_directions_and_saturation():
    flow = np.array([[[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, -1.0], [0.0, 1.0], [3.0, 0.0]]])
    img = viz.flow_to_rgb(flow, max_radius=1.0)
    assert img.dtype == np.uint8 and img.shape == (1, 6, 3)
    np.testing.assert_array_equal(img[0, 0], [255, 255, 255])  # zero flow is white
    r, left, up, down = img[0, 1].astype(int), img[0, 2].astype(int), img[0, 3].astype(int), img[0, 4].astype(int)
    assert r[0] == 255 and r[1] < 60 and r[2] < 60  # right = red
    assert left[0] < 60 and left[1] > 200 and left[2] > 200  # left = cyan
    assert up[2] > 200 and up[1] < 60  # up = blue / violet
    assert down[0] > 200 and down[1] > 150 and down[2] < 60  # down = orange / yellow
    # beyond max_radius: same hue, darkened to 75 %
    assert img[0, 5, 0] == int(np.floor(255 * 0.75)) and img[0, 5, 1] < 40
    # invalid pixels get the invalid colour; the default radius is the 99th percentile
    img2 = viz.flow_to_rgb(flow, valid=np.array([[True] * 5 + [False]]), invalid_color=(1, 2, 3))
    np.testing.assert_array_equal(img2[0, 5], [1, 2, 3])
    assert viz.flow_max_radius(flow, np.array([[True] * 5 + [False]])) == pytest.approx(1.0)
    with pytest.raises(ValueError):
        viz.flow_to_rgb(np.zeros((2, 2, 3)))


@pytest.mark.quick
def test_disparity_and_voxel_pictures():
    disp = np.array([[0.0, 5.0, 10.0, np.nan]])
    img = viz.disparity_to_rgb(disp, vmax=10.0, valid=np.array([[False, True, True, True]]))
    np.testing.assert_array_equal(img[0, 0], [255, 255, 255])  # invalid -> white
    np.testing.assert_array_equal(img[0, 3], [255, 255, 255])  # NaN -> white
    assert img[0, 2].sum() > img[0, 1].sum()  # magma gets brighter with disparity
    vox = np.zeros((2, 2, 3))
    vox[0, 0] = [1.0, 1.0, 0.0]
    vox[1, 1] = [-2.0, 0.0, 0.0]
    pic = viz.voxels_to_rgb(vox, scale=2.0)
    np.testing.assert_array_equal(pic[0, 1], [255, 255, 255])  # no events: white
    np.testing.assert_array_equal(pic[0, 0], [255, 0, 0])  # positive sum: red
    np.testing.assert_array_equal(pic[1, 1], [0, 0, 255])  # negative: blue
    grid = viz.voxel_bins_grid(np.random.default_rng(0).normal(size=(4, 5, 15)), cols=5, gap=1)
    assert grid.shape == (3 * 4 + 2, 5 * 5 + 4, 3)


def test_panels_written_atomically(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(32, 48, 15)) * (rng.random((32, 48, 15)) < 0.3)
    flow = rng.normal(size=(32, 48, 2))
    valid = rng.random((32, 48)) < 0.5
    out = viz.sample_panel(tmp_path / "sub" / "flow.png", "flow", v, v, pred=flow, gt=flow * 0.5, valid=valid,
                           title="flow sample")
    img = _read_png(out)
    assert img.shape[0] > 100 and img.shape[1] > 200
    assert len(np.unique(img.reshape(-1, 4), axis=0)) > 50  # real content, not a blank canvas
    disp = np.abs(flow[..., 0]) * 4
    out2 = viz.sample_panel(tmp_path / "disp.png", "disparity", v, v, pred=disp, gt=disp * valid, valid=valid)
    assert _read_png(out2).shape[1] > 200
    tiles = viz.sample_tiles("disparity", v, None, gt=disp, valid=valid)
    assert [t.title.split(":")[0] for t in tiles] == ["events", "ground truth (white = no GT)"]
    assert tiles[1].label == "disparity [px]"  # colour bar in px
    viz.save_rgb(tmp_path / "wheel.png", viz.flow_wheel_key(33))
    assert _read_png(tmp_path / "wheel.png").shape == (33, 33, 4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["disp.png", "sub", "wheel.png"]  # no temp files left
    with pytest.raises(ValueError):
        viz.sample_tiles("depth")
