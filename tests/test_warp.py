"""Bilinear sampling and warping against an explicit-loop model of PyTorch's grid_sample."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from ematch_jax.model.warp import bilinear_sample, coords_grid, disparity_to_displacement, warp


def grid_sample_loops(img, coords):
    """grid_sample(bilinear, zeros, align_corners=True) of NHWC ``img`` at pixel ``coords``,
    with the grid normalised as 2x/(W-1)-1 and un-normalised again, by explicit loops."""
    b, h, w, c = img.shape
    _, oh, ow, _ = coords.shape
    out = np.zeros((b, oh, ow, c))
    for n in range(b):
        for i in range(oh):
            for j in range(ow):
                gx = 2 * coords[n, i, j, 0] / (w - 1) - 1
                gy = 2 * coords[n, i, j, 1] / (h - 1) - 1
                ix = (gx + 1) / 2 * (w - 1)
                iy = (gy + 1) / 2 * (h - 1)
                x0, y0 = int(np.floor(ix)), int(np.floor(iy))
                for xx, yy in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
                    wgt = (1 - abs(ix - xx)) * (1 - abs(iy - yy))
                    if 0 <= xx < w and 0 <= yy < h:
                        out[n, i, j] += wgt * img[n, yy, xx]
    return out


@pytest.mark.quick
def test_coords_grid():
    g = coords_grid(2, 3, 4, dtype=jnp.float32)
    chex.assert_shape(g, (2, 3, 4, 2))
    chex.assert_type(g, jnp.float32)
    np.testing.assert_array_equal(g[1, 2, 3], [3.0, 2.0])      # (x, y)
    np.testing.assert_array_equal(g[0, :, 1, 0], [1, 1, 1])


def test_bilinear_sample_matches_grid_sample_loops():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        img = rng.normal(size=(2, 4, 5, 3))
        coords = rng.uniform(-2.0, 6.5, size=(2, 3, 6, 2))
        coords[0, 0, 0] = [4.0, 3.0]          # exactly the last pixel
        coords[0, 0, 1] = [-1.0, 1.5]         # one column left of the image: only x = -1 taps
        coords[0, 0, 2] = [2.0, 1.0]          # integer position: the pixel itself
        coords[0, 0, 3] = [-0.5, -0.5]        # straddles the corner: one tap in
        coords[0, 0, 4] = [40.0, -30.0]       # far outside
        out = bilinear_sample(jnp.asarray(img), jnp.asarray(coords))
        chex.assert_shape(out, (2, 3, 6, 3))
        chex.assert_type(out, jnp.float64)
        np.testing.assert_allclose(out, grid_sample_loops(img, coords), rtol=0, atol=1e-12)
        np.testing.assert_allclose(out[0, 0, 2], img[0, 1, 2], atol=1e-15)
        np.testing.assert_allclose(out[0, 0, 3], 0.25 * img[0, 0, 0], atol=1e-15)
        np.testing.assert_array_equal(out[0, 0, 4], 0.0)


@pytest.mark.quick
def test_bilinear_sample_float32_and_errors():
    img = jnp.ones((1, 3, 3, 2), jnp.float32)
    out = jax.jit(bilinear_sample)(img, jnp.full((1, 2, 2, 2), 1.25, jnp.float32))
    chex.assert_type(out, jnp.float32)
    np.testing.assert_allclose(out, 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="batch"):
        bilinear_sample(img, jnp.zeros((2, 2, 2, 2)))


def test_warp_and_disparity_displacement():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        feat = rng.normal(size=(1, 4, 6, 2))
        disp = rng.uniform(0, 3, size=(1, 4, 6))
        dis = disparity_to_displacement(jnp.asarray(disp))
        chex.assert_shape(dis, (1, 4, 6, 2))
        np.testing.assert_array_equal(dis[..., 0], -disp)
        np.testing.assert_array_equal(dis[..., 1], 0.0)
        np.testing.assert_array_equal(disparity_to_displacement(jnp.asarray(disp)[..., None]), dis)
        out = warp(jnp.asarray(feat), dis)
        grid = np.stack(np.meshgrid(np.arange(6), np.arange(4), indexing="xy"), -1)[None]
        np.testing.assert_allclose(out, grid_sample_loops(feat, grid + np.asarray(dis)), atol=1e-12)
        # an integer shift by one column: x + 1
        shift = np.zeros((1, 4, 6, 2)); shift[..., 0] = 1.0
        out = warp(jnp.asarray(feat), jnp.asarray(shift))
        np.testing.assert_array_equal(out[:, :, :5], feat[:, :, 1:])
        np.testing.assert_array_equal(out[:, :, 5], 0.0)


def test_bilinear_sample_gradients():
    rng = np.random.default_rng(2)
    with jax.enable_x64(True):
        img = jnp.asarray(rng.normal(size=(1, 3, 4, 2)))
        coords = jnp.asarray(rng.uniform(-1.0, 4.0, size=(1, 2, 3, 2)))
        check_grads(jax.jit(bilinear_sample), (img, coords), order=1, modes=("fwd", "rev"))
        disp = jnp.asarray(rng.uniform(-1.5, 1.5, size=(1, 3, 4, 2)))
        check_grads(jax.jit(warp), (img, disp), order=1, modes=("fwd", "rev"))


@pytest.mark.quick
def test_bfloat16_image_keeps_float32_coordinates():
    # bfloat16 cannot represent 150.5 (it would round to 150): the coordinates must stay float32
    img = jnp.zeros((1, 2, 160, 1), jnp.bfloat16).at[:, :, 151].set(1.0)
    out = jax.jit(bilinear_sample)(img, jnp.asarray([[[[150.5, 0.0]]]], jnp.float32))
    chex.assert_type(out, jnp.bfloat16)
    np.testing.assert_array_equal(np.asarray(out, np.float32).ravel(), [0.5])
