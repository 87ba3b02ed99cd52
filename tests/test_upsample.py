"""Bilinear resizing (both corner conventions) and RAFT convex upsampling against explicit loops."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from ematch_jax.model.upsample import convex_upsample, resize_bilinear, upsample_displacement


def interpolate_loops(x, size, align_corners):
    """F.interpolate(mode='bilinear', size=size) of NHWC ``x`` by explicit loops (ATen's rule)."""
    b, h, w, c = x.shape
    oh, ow = size

    def src(d, n_in, n_out):
        if align_corners:
            s = d * (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
        else:
            s = max((d + 0.5) * n_in / n_out - 0.5, 0.0)
        i0 = min(int(np.floor(s)), n_in - 1)
        i1 = min(i0 + 1, n_in - 1)
        return i0, i1, s - i0

    out = np.zeros((b, oh, ow, c))
    for i in range(oh):
        y0, y1, ly = src(i, h, oh)
        for j in range(ow):
            x0, x1, lx = src(j, w, ow)
            out[:, i, j] = ((1 - ly) * ((1 - lx) * x[:, y0, x0] + lx * x[:, y0, x1])
                            + ly * ((1 - lx) * x[:, y1, x0] + lx * x[:, y1, x1]))
    return out


@pytest.mark.parametrize("align_corners", [True, False])
@pytest.mark.parametrize("size", [(6, 8), (2, 7), (3, 1), (5, 3)])
def test_resize_matches_interpolate_loops(size, align_corners):
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        x = rng.normal(size=(2, 3, 4, 2))
        out = resize_bilinear(jnp.asarray(x), size, align_corners=align_corners)
        chex.assert_shape(out, (2,) + size + (2,))
        chex.assert_type(out, jnp.float64)
        np.testing.assert_allclose(out, interpolate_loops(x, size, align_corners), atol=1e-12)


@pytest.mark.quick
def test_resize_known_values():
    x = jnp.asarray([0.0, 1.0], jnp.float32).reshape(1, 1, 2, 1)
    up_true = resize_bilinear(x, (1, 4), align_corners=True)[0, 0, :, 0]
    up_false = resize_bilinear(x, (1, 4), align_corners=False)[0, 0, :, 0]
    chex.assert_type(up_true, jnp.float32)
    np.testing.assert_allclose(up_true, [0, 1 / 3, 2 / 3, 1], atol=1e-6)
    np.testing.assert_allclose(up_false, [0, 0.25, 0.75, 1], atol=1e-6)
    same = jnp.arange(6.0).reshape(1, 2, 3, 1)
    assert resize_bilinear(same, (2, 3), align_corners=False) is same


def test_upsample_displacement():
    rng = np.random.default_rng(1)
    with jax.enable_x64(True):
        flow = rng.normal(size=(1, 3, 5, 2))
        up = upsample_displacement(jnp.asarray(flow), 4)
        chex.assert_shape(up, (1, 12, 20, 2))
        np.testing.assert_allclose(up, 4 * interpolate_loops(flow, (12, 20), True), atol=1e-12)
        # corner-aligned: the corners keep their (scaled) values
        np.testing.assert_allclose(up[0, -1, -1], 4 * flow[0, -1, -1], atol=1e-12)


def convex_loops(flow, mask, f):
    """RAFT's upsample_flow with mask, NHWC, by explicit loops."""
    b, h, w, d = flow.shape
    out = np.zeros((b, h * f, w * f, d))
    for n in range(b):
        for y in range(h):
            for x in range(w):
                for i in range(f):
                    for j in range(f):
                        logits = np.array([mask[n, y, x, k * f * f + i * f + j] for k in range(9)])
                        p = np.exp(logits - logits.max())
                        p /= p.sum()
                        acc = np.zeros(d)
                        for k in range(9):
                            yy, xx = y + k // 3 - 1, x + k % 3 - 1
                            if 0 <= yy < h and 0 <= xx < w:
                                acc += p[k] * f * flow[n, yy, xx]
                        out[n, y * f + i, x * f + j] = acc
    return out


@pytest.mark.parametrize("d", [2, 1])
def test_convex_upsample_matches_loops(d):
    rng = np.random.default_rng(2)
    f = 3
    with jax.enable_x64(True):
        flow = rng.normal(size=(2, 3, 4, d))
        mask = 2 * rng.normal(size=(2, 3, 4, 9 * f * f))
        out = convex_upsample(jnp.asarray(flow), jnp.asarray(mask), f)
        chex.assert_shape(out, (2, 9, 12, d))
        chex.assert_type(out, jnp.float64)
        np.testing.assert_allclose(out, convex_loops(flow, mask, f), atol=1e-12)
    with pytest.raises(ValueError, match="mask"):
        convex_upsample(jnp.zeros((1, 2, 2, 2)), jnp.zeros((1, 2, 2, 9 * 4)), 4)


def test_upsample_gradients():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        flow = jnp.asarray(rng.normal(size=(1, 2, 3, 2)))
        mask = jnp.asarray(rng.normal(size=(1, 2, 3, 9 * 4)))
        check_grads(jax.jit(lambda a, m: convex_upsample(a, m, 2)), (flow, mask), order=1,
                    modes=("fwd", "rev"))
        check_grads(jax.jit(lambda a: resize_bilinear(a, (3, 5), align_corners=False)), (flow,),
                    order=1, modes=("rev",))
