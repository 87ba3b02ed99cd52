"""Softmax matchers against independent NumPy loops; chunking; gradients."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import ematch_jax.model.matching as matching
from ematch_jax.model.matching import MATCHERS, get_matcher, global_1d, global_2d, local_1d, local_2d


def softmax(a):
    e = np.exp(a - a.max())
    return e / e.sum()


def global_2d_loops(f0, f1):
    b, h, w, c = f0.shape
    out = np.zeros((b, h, w, 2))
    for n in range(b):
        for y in range(h):
            for x in range(w):
                corr = np.array([[f0[n, y, x] @ f1[n, v, u] for u in range(w)] for v in range(h)]) / np.sqrt(c)
                p = softmax(corr.ravel()).reshape(h, w)
                out[n, y, x] = [(p.sum(0) * np.arange(w)).sum() - x, (p.sum(1) * np.arange(h)).sum() - y]
    return out


def global_1d_loops(f0, f1):
    b, h, w, c = f0.shape
    out = np.zeros((b, h, w, 1))
    for n in range(b):
        for y in range(h):
            for x in range(w):
                cand = np.arange(x + 1)                     # x' <= x only; the rest get exp(-1e9) = 0
                p = softmax(np.array([f0[n, y, x] @ f1[n, y, u] for u in cand]) / np.sqrt(c))
                out[n, y, x, 0] = x - (p * cand).sum()
    return out


def local_loops(f0, f1, offsets):
    b, h, w, c = f0.shape
    out = np.zeros((b, h, w, 2))
    for n in range(b):
        for y in range(h):
            for x in range(w):
                ok = [(dx, dy) for dx, dy in offsets if 0 <= x + dx < w and 0 <= y + dy < h]
                p = softmax(np.array([f0[n, y, x] @ f1[n, y + dy, x + dx] for dx, dy in ok]) / np.sqrt(c))
                out[n, y, x] = (p[:, None] * np.array(ok, float)).sum(0)
    return out


def feats(shape, seed=0, scale=1.0):
    rng = np.random.default_rng(seed)
    return scale * rng.normal(size=shape), scale * rng.normal(size=shape)


@pytest.mark.quick
def test_registry():
    assert set(MATCHERS) == {"global_2d", "global_1d", "local_2d", "local_1d"}
    assert get_matcher("local_1d") is local_1d
    with pytest.raises(ValueError, match="unknown matcher"):
        get_matcher("nope")


def test_matchers_match_loops():
    f0, f1 = feats((2, 3, 5, 4), scale=1.5)
    offsets2 = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    with jax.enable_x64(True):
        a0, a1 = jnp.asarray(f0), jnp.asarray(f1)
        for name, ref in [("global_2d", global_2d_loops(f0, f1)),
                          ("global_1d", global_1d_loops(f0, f1)),
                          ("local_2d", local_loops(f0, f1, offsets2)),
                          ("local_1d", -local_loops(f0, f1, [(dx, 0) for dx in (-1, 0, 1)])[..., :1])]:
            out = jax.jit(lambda x, y: get_matcher(name)(x, y, radius=1))(a0, a1)
            chex.assert_shape(out, (2, 3, 5, ref.shape[-1]))
            chex.assert_type(out, jnp.float64)
            np.testing.assert_allclose(out, ref, atol=1e-12, err_msg=name)
    out32 = global_2d(jnp.asarray(f0, jnp.float32), jnp.asarray(f1, jnp.float32), radius=None)
    chex.assert_type(out32, jnp.float32)


def test_recovers_a_known_shift():
    rng = np.random.default_rng(3)

    def sharp(shape):          # unit vectors times 30: self-correlation 112, others ~N(0, 14)
        v = rng.normal(size=shape)
        return 30.0 * v / np.linalg.norm(v, axis=-1, keepdims=True)

    with jax.enable_x64(True):
        f1 = sharp((1, 6, 8, 64))
        f0 = np.roll(f1, shift=(-1, 2), axis=(1, 2))      # f0(y, x) = f1(y + 1, x - 2): flow (-2, +1)
        flow = jax.jit(global_2d)(jnp.asarray(f0), jnp.asarray(f1))
        np.testing.assert_allclose(flow[0, :5, 2:], np.broadcast_to([-2.0, 1.0], (5, 6, 2)), atol=1e-6)
        res = jax.jit(lambda x, y: local_2d(x, y, radius=2))(jnp.asarray(f0), jnp.asarray(f1))
        np.testing.assert_allclose(res[0, :5, 2:], np.broadcast_to([-2.0, 1.0], (5, 6, 2)), atol=1e-6)
        left = sharp((1, 3, 8, 64))
        right = np.roll(left, shift=-3, axis=2)            # right(x) = left(x + 3): disparity 3
        d = jax.jit(global_1d)(jnp.asarray(left), jnp.asarray(right))
        np.testing.assert_allclose(d[0, :, 3:, 0], 3.0, atol=1e-6)
        d = jax.jit(lambda x, y: local_1d(x, y, radius=4))(jnp.asarray(left), jnp.asarray(right))
        np.testing.assert_allclose(d[0, :, 3:, 0], 3.0, atol=1e-6)


@pytest.mark.parametrize("chunk", [1, 4, 7])
def test_chunked_equals_unchunked(chunk, monkeypatch):
    f0, f1 = feats((2, 4, 5, 3), seed=1, scale=2.0)
    with jax.enable_x64(True):
        a0, a1 = jnp.asarray(f0), jnp.asarray(f1)
        for fn in (global_2d, global_1d):
            full = fn(a0, a1)
            np.testing.assert_allclose(fn(a0, a1, chunk_size=chunk), full, rtol=0, atol=1e-12)
        if chunk == 4:   # the automatic chunking path
            auto = matching._auto_chunk(20, 4, None, max_elements=64)
            assert auto == 8 and matching._auto_chunk(20, 20, None, max_elements=64) == 1
            assert matching._auto_chunk(20, 3, None, max_elements=64) is None


def test_matcher_gradients():
    f0, f1 = feats((1, 3, 4, 3), seed=2)
    with jax.enable_x64(True):
        args = (jnp.asarray(f0), jnp.asarray(f1))
        for name in MATCHERS:
            fn = jax.jit(lambda a, b, name=name: get_matcher(name)(a, b, radius=1))
            check_grads(fn, args, order=1, modes=("fwd", "rev"))
        # chunked (rematerialised per chunk) gives the same gradient, also under jax.checkpoint
        loss = lambda fn: jax.jit(jax.grad(lambda a, b: jnp.sum(jnp.sin(fn(a, b))), argnums=(0, 1)))
        ref = loss(global_2d)(*args)
        got = loss(jax.checkpoint(lambda a, b: global_2d(a, b, chunk_size=5)))(*args)
        for r, g in zip(ref, got):
            np.testing.assert_allclose(g, r, atol=1e-12)
        ref = loss(global_1d)(*args)
        got = loss(jax.checkpoint(lambda a, b: global_1d(a, b, chunk_size=2)))(*args)
        for r, g in zip(ref, got):
            np.testing.assert_allclose(g, r, atol=1e-12)


def test_bfloat16_features_give_float32_results():
    f0, f1 = feats((1, 2, 40, 8), seed=4)
    bf = [jnp.asarray(f, jnp.bfloat16) for f in (f0, f1)]
    ref = [jnp.asarray(f, jnp.bfloat16).astype(jnp.float32) for f in (f0, f1)]
    for name in ("global_2d", "local_1d"):
        fn = jax.jit(lambda a, b, name=name: get_matcher(name)(a, b, radius=4))
        out = fn(*bf)
        chex.assert_type(out, jnp.float32)
        # the same bfloat16 values in float32: only the products' rounding differs
        np.testing.assert_allclose(out, fn(*ref), atol=0.05)


@pytest.mark.parametrize("h,w,radius,row", [(9, 17, 4, False), (3, 20, 4, True), (16, 8, 1, False)])
def test_tiled_window_correlation_equals_per_offset_loop(h, w, radius, row):
    f0, f1 = feats((2, h, w, 3), seed=5)
    offsets = (np.array([(dx, 0) for dx in range(-radius, radius + 1)]) if row
               else matching.window_offsets_2d(radius))
    with jax.enable_x64(True):
        a0, a1 = jnp.asarray(f0), jnp.asarray(f1)
        tiled = jax.jit(lambda a, b: matching._window_correlation(a, b, offsets, jnp.float64))(a0, a1)
        loop = jax.jit(lambda a, b: matching._window_correlation_loop(a, b, offsets, jnp.float64))(a0, a1)
        chex.assert_shape(tiled, (2, h, w, len(offsets)))
        np.testing.assert_allclose(tiled, loop, rtol=0, atol=1e-12)
        # offset (dx, dy) of pixel (y, x) is f0(y, x) . f1(y + dy, x + dx) / sqrt(C)
        k = len(offsets) - 1
        dx, dy = offsets[k]
        np.testing.assert_allclose(tiled[1, 0, 0, k], f0[1, 0, 0] @ f1[1, dy, dx] / np.sqrt(3), atol=1e-12)
