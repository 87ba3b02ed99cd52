"""The native CPU weight-gradient kernels (ematch_jax/kernels/native/conv_weight_grad.cc, matmul_tn.cc) against XLA's own,
and the convolutions and dense layers of ``cpu_ops()`` (``CpuConv``, ``CpuDotGeneral``) that call them."""
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import need_native_kernels

from ematch_jax.kernels import CpuOptions, cpu_ops, cpu_ops_unavailable_reason, native, resolve_ops
from ematch_jax.kernels import weight_grad as cw
from ematch_jax.kernels.conv import CpuConv, CpuDotGeneral
from ematch_jax.model.ops import Ops

DENSE_TARGET = "ematch_jax_dense_f32"


def _xla_weight_grad(x, dy, kernel_hw, strides, padding):
    w0 = jnp.zeros(tuple(kernel_hw) + (x.shape[-1], dy.shape[-1]), x.dtype)
    conv = lambda w: jax.lax.conv_general_dilated(x, w, strides, padding,  # noqa: E731
                                                  dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return jax.vjp(conv, w0)[1](dy)[0]


GEOMETRIES = [
    # (n, h, w, ci, co, kernel, strides, padding): remainders of the 12/16-channel tiles and of the
    # 16-wide output vectors, strides 2 and (1, 2), 5x5, the 7x7 stride-2 stem, no padding, 1x3
    (2, 7, 10, 5, 3, (3, 3), (1, 1), ((1, 1), (1, 1))),
    (1, 9, 11, 17, 40, (3, 3), (2, 2), ((1, 1), (1, 1))),
    (2, 13, 9, 20, 70, (5, 5), (1, 1), ((2, 2), (2, 2))),
    (1, 12, 16, 16, 64, (7, 7), (2, 2), ((3, 3), (3, 3))),
    (1, 6, 6, 8, 16, (3, 3), (1, 1), ((0, 0), (0, 0))),
    (1, 5, 7, 3, 130, (1, 3), (1, 2), ((0, 0), (1, 1))),
    (3, 10, 8, 64, 32, (3, 3), (1, 1), ((1, 1), (1, 1))),
    (1, 4, 4, 13, 2, (3, 3), (2, 2), ((1, 1), (1, 1))),
    # 1x1: the attention's dense layers (bands sized by dy too), the stride-2 shortcut
    (2, 6, 9, 20, 70, (1, 1), (1, 1), ((0, 0), (0, 0))),
    (1, 3, 40, 24, 1030, (1, 1), (1, 1), ((0, 0), (0, 0))),
    (1, 9, 11, 17, 40, (1, 1), (2, 2), ((0, 0), (0, 0))),
]


# the 1x1 stride-1 geometries once more through the convolution kernel (else they take matmul_tn)
_CONV_KERNEL_1X1 = [g for g in GEOMETRIES if g[5:8] == ((1, 1), (1, 1), ((0, 0), (0, 0)))]


@pytest.mark.parametrize("geometry,matmul_tn_1x1", [(g, True) for g in GEOMETRIES] +
                         [(g, False) for g in _CONV_KERNEL_1X1])
def test_kernel_equals_xla_weight_gradient(geometry, matmul_tn_1x1):
    isa = need_native_kernels()
    n, h, w, ci, co, k, s, p = geometry
    ho = (h + 2 * p[0][0] - k[0]) // s[0] + 1
    wo = (w + 2 * p[1][0] - k[1]) // s[1] + 1
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, h, w, ci)), jnp.float32)
    dy = jnp.asarray(rng.normal(size=(n, ho, wo, co)), jnp.float32)
    run = lambda x, dy: cw.conv_weight_grad(x, dy, k, s, p, isa=isa, matmul_tn_1x1=matmul_tn_1x1)  # noqa: E731
    ours = jax.jit(run)(x, dy)
    chex.assert_shape(ours, k + (ci, co))
    chex.assert_type(ours, jnp.float32)
    with jax.enable_x64(True):
        ref = _xla_weight_grad(jnp.asarray(x, jnp.float64), jnp.asarray(dy, jnp.float64), k, s, p)
    # float32 sums of up to n*ho*wo terms of size ~1
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), atol=2e-5 * np.sqrt(n * ho * wo), rtol=1e-5)
    # a fixed summation order: the same bits on every call
    again = jax.jit(run)(x, dy)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(again))


@pytest.mark.quick
@pytest.mark.parametrize("shape", [(1, 100, 7, 5), (2, 5000, 64, 32), (16, 300, 13, 40), (1, 3000, 130, 17),
                                   (1, 1, 1, 1), (3, 0, 4, 4)])
def test_matmul_tn_against_float64(shape):
    """c[e] = a[e]^T b[e]: row and column tails of the 6 x 16 (AVX-512 6 x 64) tiles, K in one to four parts,
    batches, K = 0; the same bits on one thread as on all of them."""
    isa = need_native_kernels()
    e, k, m, n = shape
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(e, k, m)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(e, k, n)), jnp.float32)
    ours = np.asarray(jax.jit(lambda a, b: cw.matmul_tn(a, b, isa=isa))(a, b))
    assert ours.shape == (e, m, n) and ours.dtype == np.float32
    ref = np.einsum("ekm,ekn->emn", np.asarray(a, np.float64), np.asarray(b, np.float64))
    np.testing.assert_allclose(ours, ref, atol=2e-6 * np.sqrt(max(k, 1)) * 4, rtol=1e-5)
    one_thread = jax.jit(lambda a, b: cw.matmul_tn(a, b, isa=isa, threads=1))(a, b)
    np.testing.assert_array_equal(np.asarray(one_thread), ours)


@pytest.mark.quick
def test_matmul_tn_refuses_bad_operands():
    isa = need_native_kernels()
    with pytest.raises(ValueError, match="weight_grad.py.*matmul_tn.*\\(E, K, M\\)"):
        cw.matmul_tn(jnp.zeros((1, 8, 4), jnp.float32), jnp.zeros((1, 7, 4), jnp.float32), isa=isa)
    with pytest.raises(ValueError, match="float32"):
        cw.matmul_tn(jnp.zeros((1, 8, 4), jnp.float16), jnp.zeros((1, 8, 4), jnp.float16), isa=isa)
    with pytest.raises(ValueError, match="matmul_tn"):
        cw.matmul_tn(jnp.zeros((8, 4), jnp.float32), jnp.zeros((8, 4), jnp.float32), isa=isa)


@pytest.mark.quick
def test_kernel_refuses_inconsistent_shapes():
    isa = need_native_kernels()
    x = jnp.zeros((1, 8, 8, 4), jnp.float32)
    with pytest.raises(ValueError, match="weight_grad.py"):
        cw.conv_weight_grad(x, jnp.zeros((1, 7, 8, 2), jnp.float32), (3, 3), (1, 1), ((1, 1), (1, 1)), isa=isa)
    with pytest.raises(ValueError, match="float32"):
        cw.conv_weight_grad(x.astype(jnp.float16), jnp.zeros((1, 8, 8, 2), jnp.float16), (3, 3), (1, 1),
                            ((1, 1), (1, 1)), isa=isa)
    with pytest.raises(ValueError, match="symmetric"):
        cw.conv_weight_grad(x, jnp.zeros((1, 7, 7, 2), jnp.float32), (3, 3), (1, 1), ((0, 1), (0, 1)), isa=isa)


def _custom_calls(fn, *args) -> str:
    return jax.jit(fn).lower(*args).as_text()


def test_cpu_conv_routes_float32_weight_gradients_to_the_kernel():
    """``CpuConv`` (what ``cpu_ops().conv`` is) in float32 takes its weight gradient from the kernel (same values
    as XLA's, same forward bits, XLA's input gradient); ``CpuOptions(native_weight_grad=False)`` or float64
    give XLA's own program back."""
    isa = need_native_kernels()
    target = native.target(cw.TARGET, isa)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 9, 12, 24)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 24, 40)) / 15, jnp.float32)
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    conv, xla_conv = CpuConv(CpuOptions(isa=isa)), CpuConv(CpuOptions(isa=isa, native_weight_grad=False))
    assert cpu_ops(CpuOptions(isa=isa)).conv == conv
    for strides in ((1, 1), (2, 2)):
        ours = lambda x, w, c=conv: c(x, w, strides, ((1, 1), (1, 1)), dimension_numbers=dn)  # noqa: E731
        ref = lambda x, w: jax.lax.conv_general_dilated(x, w, strides, ((1, 1), (1, 1)), dimension_numbers=dn)  # noqa: E731
        out, vjp = jax.vjp(ours, x, w)
        dy = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
        gx, gw = vjp(dy)
        rout, rvjp = jax.vjp(ref, x, w)
        rx, rw = rvjp(dy)
        np.testing.assert_array_equal(out, rout)
        np.testing.assert_array_equal(gx, rx)
        np.testing.assert_allclose(gw, rw, atol=1e-4, rtol=1e-5)
        grad = lambda f: lambda x, w: jax.grad(lambda w_: jnp.sum(f(x, w_) ** 2))(w)  # noqa: E731
        assert target in _custom_calls(grad(ours), x, w)
        plain = lambda x, w: xla_conv(x, w, strides, ((1, 1), (1, 1)), dimension_numbers=dn)  # noqa: E731
        assert cw.TARGET not in _custom_calls(grad(plain), x, w)
        np.testing.assert_array_equal(jax.grad(lambda w_: jnp.sum(plain(x, w_) * dy))(w), rw)
    with jax.enable_x64(True):
        x64, w64 = jnp.asarray(x, jnp.float64), jnp.asarray(w, jnp.float64)
        text = _custom_calls(lambda x, w: jax.grad(lambda w_: jnp.sum(conv(
            x, w_, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn) ** 2))(w), x64, w64)
        assert cw.TARGET not in text


def test_cpu_ops_route_1x1_convolutions_and_dense_layers_to_the_kernel():
    """1x1 convolutions (stride 1 and 2) and ``CpuDotGeneral`` on NHWC features (what the attention's
    ``nnx.Linear`` layers call) take a native weight gradient (stride 1: matmul_tn, stride 2: the
    convolution kernel): XLA's forward bits (and, for the convolutions, input gradient bits; the dense
    layer's comes from the dense kernel), the weight gradient to float tolerance; other operands (not NHWC,
    float64) go to lax unchanged."""
    isa = need_native_kernels()
    options = CpuOptions(isa=isa)
    conv, dot_general = CpuConv(options), CpuDotGeneral(options)
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(2, 7, 10, 24)), jnp.float32)
    w1 = jnp.asarray(rng.normal(size=(1, 1, 24, 40)) / 5, jnp.float32)
    dn = jax.lax.conv_dimension_numbers(x.shape, w1.shape, ("NHWC", "HWIO", "NHWC"))
    cases = [(lambda x, w, s=s: conv(x, w, s, ((0, 0), (0, 0)), dimension_numbers=dn),
              lambda x, w, s=s: jax.lax.conv_general_dilated(x, w, s, ((0, 0), (0, 0)), dimension_numbers=dn),
              w1) for s in ((1, 1), (2, 2))]
    dims = (((3,), (0,)), ((), ()))
    cases.append((lambda x, w: dot_general(x, w, dims), lambda x, w: jax.lax.dot_general(x, w, dims), w1[0, 0]))
    for i, (ours, ref, w) in enumerate(cases):
        out, vjp = jax.vjp(ours, x, w)
        dy = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
        (gx, gw), (rout, rvjp) = vjp(dy), jax.vjp(ref, x, w)
        rx, rw = rvjp(dy)
        np.testing.assert_array_equal(out, rout)
        if i < 2:
            np.testing.assert_array_equal(gx, rx)
        else:  # the dense layer's input gradient is native/dense.cc's (dy @ w.T): float tolerance
            np.testing.assert_allclose(gx, rx, atol=1e-5, rtol=1e-5)
            assert native.target(DENSE_TARGET, isa) in _custom_calls(
                lambda x, w: jax.grad(lambda x_: jnp.sum(ours(x_, w) ** 2))(x), x, w)
        np.testing.assert_allclose(gw, rw, atol=1e-4, rtol=1e-5)
        target = native.target(cw.TARGET if i == 1 else cw.MATMUL_TN_TARGET, isa)
        assert target in _custom_calls(lambda x, w: jax.grad(lambda w_: jnp.sum(ours(x, w_) ** 2))(w), x, w)
    # native_dense_grad=False: the dense layer's input gradient is XLA's (bits), the weight gradient still native
    no_dense = CpuDotGeneral(CpuOptions(isa=isa, native_dense_grad=False))
    gx = jax.grad(lambda x_: jnp.sum(no_dense(x_, w1[0, 0], dims) * out))(x)
    np.testing.assert_array_equal(gx, jax.grad(lambda x_: jnp.sum(jax.lax.dot_general(x_, w1[0, 0], dims) * out))(x))
    # a (B, L, C) operand is not NHWC, float64 is not the kernel's: lax's own program
    x3 = x.reshape(2, 70, 24)
    dims3 = (((2,), (0,)), ((), ()))
    for target in (cw.TARGET, cw.MATMUL_TN_TARGET):
        assert target not in _custom_calls(
            lambda x, w: jax.grad(lambda w_: jnp.sum(dot_general(x, w_, dims3) ** 2))(w), x3, w1[0, 0])
        with jax.enable_x64(True):
            x64, w64 = jnp.asarray(x, jnp.float64), jnp.asarray(w1[0, 0], jnp.float64)
            assert target not in _custom_calls(
                lambda x, w: jax.grad(lambda w_: jnp.sum(dot_general(x, w_, dims) ** 2))(w), x64, w64)


@pytest.mark.quick
def test_native_weight_grad_off_falls_back_to_xla():
    """``CpuOptions(native_weight_grad=False)`` (the former ``EMATCH_JAX_NATIVE=0``, now an option of the value
    the model is built with): no kernel, and the gradients still come (from XLA); ``Ops().conv`` is lax's."""
    isa = need_native_kernels()
    x = jnp.ones((1, 6, 6, 4))
    w = jnp.ones((3, 3, 4, 8))
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    for conv in (CpuConv(CpuOptions(isa=isa, native_weight_grad=False, winograd=False)), Ops().conv):
        f = lambda w, conv=conv: jnp.sum(conv(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn))  # noqa: E731
        assert cw.TARGET not in jax.jit(jax.grad(f)).lower(w).as_text()
        assert float(jax.grad(f)(w)[1, 1, 0, 0]) == 36.0  # every output pixel sees x's centre tap


@pytest.mark.quick
def test_build_failure_is_reported_not_raised(tmp_path, monkeypatch):
    """A compiler that fails leaves the kernels unavailable with the reason (``cpu_ops`` raises it, ``--ops auto``
    warns and runs XLA), not an error at import, and nothing half-written in the cache."""
    monkeypatch.setattr(native, "_LOADED", {})
    monkeypatch.setattr(native, "_ERRORS", {})
    monkeypatch.setattr(native, "_cpu_flags", lambda: frozenset({"avx2", "fma"}))
    monkeypatch.setenv("EMATCH_JAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(native, "_compiler", lambda: shutil.which("false") or "/bin/false")
    options = CpuOptions(isa="avx2")
    reason = cpu_ops_unavailable_reason(options)
    assert reason is not None and "failed" in reason
    assert not native.available("avx2")
    with pytest.raises(RuntimeError, match="failed"):
        cpu_ops(options)
    with pytest.warns(RuntimeWarning, match="failed"):
        assert resolve_ops("auto", options) == Ops()
    assert not list((tmp_path / "cache").glob("*.so"))  # nothing half-written left behind
