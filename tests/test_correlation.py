"""On-the-fly correlation lookup == sampling the all-pairs volume (the release's CorrBlock)."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from conftest import need_native_kernels

from ematch_jax.kernels import CpuOptions, cpu_ops, native
from ematch_jax.kernels.correlation import MAX_CHANNELS, CpuCorrelation, native_window_dots
from ematch_jax.model.correlation import METHODS, all_pairs_correlation, local_correlation_lookup, lookup_from_volume
from ematch_jax.model.warp import bilinear_sample

lookup = jax.jit(local_correlation_lookup, static_argnames=("radius", "method", "unroll"))
volume_lookup = jax.jit(lambda f0, f1, c, radius: lookup_from_volume(all_pairs_correlation(f0, f1), c, radius),
                        static_argnums=3)


def inputs(b=2, h=4, w=5, c=3, seed=0, spread=7.0, special=True):
    rng = np.random.default_rng(seed)
    f0 = rng.normal(size=(b, h, w, c))
    f1 = rng.normal(size=(b, h, w, c))
    coords = rng.uniform(-spread, max(h, w) + spread, size=(b, h, w, 2))
    if not special:                     # no kinks (integer coordinates) for finite differences
        return f0, f1, coords
    coords[0, 0, 0] = [2.0, 1.0]        # integer position
    coords[0, 0, 1] = [w - 1, h - 1]    # last pixel
    coords[0, 0, 2] = [-0.5, 3.25]      # straddles the left border
    coords[0, 0, 3] = [1e4, -1e4]       # far outside: all zeros
    return f0, f1, coords


NATIVE_TARGET = "ematch_jax_local_correlation_f32"


@pytest.mark.parametrize("method,unroll", [(m, 1) for m in METHODS] + [("taps", 5)])
def test_lookup_equals_volume_lookup(method, unroll):
    f0, f1, coords = inputs()
    with jax.enable_x64(True):
        a0, a1, c = jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(coords)
        out = lookup(a0, a1, c, radius=2, method=method, unroll=unroll)
        chex.assert_shape(out, (2, 4, 5, 25))
        chex.assert_type(out, jnp.float64)
        ref = volume_lookup(a0, a1, c, 2)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(out[0, 0, 3], 0.0)


@pytest.mark.quick
def test_lookup_radius4_default_and_float32():
    f0, f1, coords = inputs(b=1, h=3, w=4, c=5, seed=1)
    with jax.enable_x64(True):
        a0, a1, c = jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(coords)
        out = lookup(a0, a1, c)
        chex.assert_shape(out, (1, 3, 4, 81))
        np.testing.assert_allclose(out, volume_lookup(a0, a1, c, 4), atol=1e-12)
    out32 = lookup(jnp.asarray(f0, jnp.float32), jnp.asarray(f1, jnp.float32),
                                              jnp.asarray(coords, jnp.float32))
    chex.assert_type(out32, jnp.float32)
    np.testing.assert_allclose(out32, out, atol=1e-4)


@pytest.mark.quick
def test_channel_order_and_linearity():
    """Channel i*(2r+1)+j samples at (x + i - r, y + j - r): x offset outer, y inner (RAFT's order),
    and the lookup is f0 . bilinear_sample(f1, coords + offset) / sqrt(C)."""
    r, k = 2, 5
    f0, f1, coords = inputs(b=1, h=6, w=7, c=4, seed=2, spread=2.0)
    with jax.enable_x64(True):
        out = np.asarray(lookup(jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(coords), radius=r))
        # integer coordinates: plain dot products with the neighbours, by loops
        x, y = 2, 1
        for i in range(k):
            for j in range(k):
                xx, yy = x + i - r, y + j - r
                want = f0[0, 0, 0] @ f1[0, yy, xx] / 2.0 if (0 <= xx < 7 and 0 <= yy < 6) else 0.0
                np.testing.assert_allclose(out[0, 0, 0, i * k + j], want, atol=1e-12)
        # every pixel: linearity in f1
        for i in range(k):
            for j in range(k):
                pts = coords + np.array([i - r, j - r], float)
                s = np.asarray(jax.jit(bilinear_sample)(jnp.asarray(f1), jnp.asarray(pts)))
                np.testing.assert_allclose(out[..., i * k + j], (f0 * s).sum(-1) / 2.0, atol=1e-12)


@pytest.mark.quick
def test_lookup_errors():
    f = jnp.zeros((1, 2, 3, 4))
    with pytest.raises(ValueError, match="coords"):
        local_correlation_lookup(f, f, jnp.zeros((1, 2, 3, 1)))
    with pytest.raises(ValueError, match="method"):
        local_correlation_lookup(f, f, jnp.zeros((1, 2, 3, 2)), method="nope")


def test_lookup_gradients():
    f0, f1, coords = inputs(b=1, h=3, w=4, c=2, seed=3, spread=1.0, special=False)
    with jax.enable_x64(True):
        args = (jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(coords))
        fn = jax.jit(lambda a, b, c: local_correlation_lookup(a, b, c, 1))
        check_grads(fn, args, order=1, modes=("fwd", "rev"))
        ref = jax.jit(lambda a, b, c: lookup_from_volume(all_pairs_correlation(a, b), c, 1))
        loss = lambda f: jax.jit(jax.grad(lambda *a: jnp.sum(jnp.cos(f(*a))), argnums=(0, 1, 2)))
        for g, want in zip(loss(fn)(*args), loss(ref)(*args)):
            np.testing.assert_allclose(g, want, atol=1e-12)


@pytest.mark.parametrize("shape,radius", [((2, 4, 5, 3), 2), ((1, 6, 7, 20), 4), ((1, 5, 9, 128), 4),
                                          ((1, 3, 4, 256), 1)])
def test_native_lookup_equals_volume_lookup_float32(shape, radius):
    """The CPU kernel (``CpuCorrelation``, what ``cpu_ops().correlation`` is): the float64 volume lookup to
    float32 rounding, the taps loop's values, the same bits on every call; the kernel runs in float32 (not
    in float64, nor with ``CpuOptions(native_correlation=False)``, nor past MAX_CHANNELS channels)."""
    isa = need_native_kernels()
    corr = CpuCorrelation(CpuOptions(isa=isa))
    assert cpu_ops(CpuOptions(isa=isa)).correlation == corr
    native_lookup = jax.jit(corr, static_argnames="radius")
    b, h, w, c = shape
    f0, f1, coords = inputs(b=b, h=h, w=w, c=c, seed=4)
    a0, a1, co = (jnp.asarray(t, jnp.float32) for t in (f0, f1, coords))
    out = native_lookup(a0, a1, co, radius=radius)
    chex.assert_shape(out, (b, h, w, (2 * radius + 1) ** 2))
    chex.assert_type(out, jnp.float32)
    with jax.enable_x64(True):
        ref = volume_lookup(jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(co, jnp.float64), radius)
    np.testing.assert_allclose(out, ref, atol=2e-6 * np.sqrt(c), rtol=1e-5)
    np.testing.assert_allclose(out, lookup(a0, a1, co, radius=radius, method="taps"), atol=2e-6 * np.sqrt(c), rtol=1e-5)
    np.testing.assert_array_equal(out, native_lookup(a0, a1, co, radius=radius))
    np.testing.assert_array_equal(out[0, 0, 3], 0.0)
    text = lambda fn, *a: jax.jit(lambda *b: fn(*b, radius=radius)).lower(*a).as_text()  # noqa: E731 (fresh trace)
    assert native.target(NATIVE_TARGET, isa) in text(corr, a0, a1, co)
    assert NATIVE_TARGET not in text(CpuCorrelation(CpuOptions(isa=isa, native_correlation=False)), a0, a1, co)
    with jax.enable_x64(True):
        assert NATIVE_TARGET not in text(corr, jnp.asarray(f0), jnp.asarray(f1), jnp.asarray(coords))
    wide = jnp.zeros((1, 2, 3, MAX_CHANNELS + 1), jnp.float32)
    assert NATIVE_TARGET not in text(corr, wide, wide, jnp.zeros((1, 2, 3, 2), jnp.float32))


@pytest.mark.quick
def test_native_lookup_gradients_equal_taps():
    """The kernel's backward pass (df0 by windows, df1 by scatter into per-part copies) against XLA's
    gradients of the taps loop, for f0, f1 and the coordinates; deterministic."""
    isa = need_native_kernels()
    f0, f1, coords = inputs(b=2, h=5, w=6, c=20, seed=5, spread=2.0)
    args = tuple(jnp.asarray(t, jnp.float32) for t in (f0, f1, coords))
    corr = CpuCorrelation(CpuOptions(isa=isa))
    grads = lambda fn: jax.jit(jax.grad(  # noqa: E731
        lambda *a: jnp.sum(jnp.cos(fn(*a, radius=2))), argnums=(0, 1, 2)))(*args)
    taps = lambda *a, radius: local_correlation_lookup(*a, radius=radius, method="taps")  # noqa: E731
    ours, ref = grads(corr), grads(taps)
    for g, want in zip(ours, ref):
        chex.assert_type(g, jnp.float32)
        np.testing.assert_allclose(g, want, atol=1e-5, rtol=1e-5)
    for g, again in zip(ours, grads(corr)):
        np.testing.assert_array_equal(g, again)


def test_native_kernel_errors():
    """A window outside the padded map is an error from the kernel (never a read out of bounds); the former
    ``method='native'`` is no method of the model's lookup (the kernel plugs in as ``window_dots``), and
    ``CpuCorrelation`` where the kernel does not apply (float64) is the taps loop."""
    isa = need_native_kernels()
    q = jnp.ones((3, 8), jnp.float32)
    flat = jnp.ones((40, 8), jnp.float32)
    bad = jnp.asarray([0, 1, 30], jnp.int32)  # 30 + (n - 1) * wp + n - 1 >= 40
    with pytest.raises(Exception, match="outside"):
        jax.block_until_ready(native_window_dots(q, flat, bad, 6, 3, isa))
    ok = native_window_dots(q, flat, jnp.asarray([0, 1, 2], jnp.int32), 6, 3, isa)
    np.testing.assert_array_equal(ok, 8.0)
    f = jnp.zeros((1, 2, 3, 4))
    with pytest.raises(ValueError, match="unknown method 'native'"):
        local_correlation_lookup(f, f, jnp.zeros((1, 2, 3, 2)), method="native")
    f0, f1, coords = inputs(b=1, h=3, w=4, c=5, seed=6)
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(t) for t in (f0, f1, coords))
        np.testing.assert_array_equal(CpuCorrelation(CpuOptions(isa=isa))(*args, radius=2),
                                      local_correlation_lookup(*args, radius=2, method="taps"))
