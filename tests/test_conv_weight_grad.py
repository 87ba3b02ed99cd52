"""The native CPU weight-gradient kernels (ematch_jax/native/conv_weight_grad.cc, matmul_tn.cc) against XLA's own."""
import os
import subprocess
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import need_native_kernels

from ematch_jax import native
from ematch_jax.model import conv_weight_grad_cpu as cw
from ematch_jax.model import layers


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
def test_kernel_equals_xla_weight_gradient(geometry, matmul_tn_1x1, monkeypatch):
    need_native_kernels()
    monkeypatch.setattr(cw, "MATMUL_TN_1X1", matmul_tn_1x1)
    n, h, w, ci, co, k, s, p = geometry
    ho = (h + 2 * p[0][0] - k[0]) // s[0] + 1
    wo = (w + 2 * p[1][0] - k[1]) // s[1] + 1
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, h, w, ci)), jnp.float32)
    dy = jnp.asarray(rng.normal(size=(n, ho, wo, co)), jnp.float32)
    ours = jax.jit(lambda x, dy: cw.conv_weight_grad(x, dy, k, s, p))(x, dy)
    chex.assert_shape(ours, k + (ci, co))
    chex.assert_type(ours, jnp.float32)
    with jax.enable_x64(True):
        ref = _xla_weight_grad(jnp.asarray(x, jnp.float64), jnp.asarray(dy, jnp.float64), k, s, p)
    # float32 sums of up to n*ho*wo terms of size ~1
    np.testing.assert_allclose(np.asarray(ours), np.asarray(ref), atol=2e-5 * np.sqrt(n * ho * wo), rtol=1e-5)
    # a fixed summation order: the same bits on every call
    again = jax.jit(lambda x, dy: cw.conv_weight_grad(x, dy, k, s, p))(x, dy)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(again))


@pytest.mark.parametrize("shape", [(1, 100, 7, 5), (2, 5000, 64, 32), (16, 300, 13, 40), (1, 3000, 130, 17),
                                   (1, 1, 1, 1), (3, 0, 4, 4)])
def test_matmul_tn_against_float64(shape, monkeypatch):
    """c[e] = a[e]^T b[e]: row and column tails of the 6 x 16 (AVX-512 6 x 64) tiles, K in one to four parts,
    batches, K = 0; the same bits on one thread as on all of them."""
    need_native_kernels()
    e, k, m, n = shape
    rng = np.random.default_rng(5)
    a = jnp.asarray(rng.normal(size=(e, k, m)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(e, k, n)), jnp.float32)
    ours = np.asarray(jax.jit(cw.matmul_tn)(a, b))
    assert ours.shape == (e, m, n) and ours.dtype == np.float32
    ref = np.einsum("ekm,ekn->emn", np.asarray(a, np.float64), np.asarray(b, np.float64))
    np.testing.assert_allclose(ours, ref, atol=2e-6 * np.sqrt(max(k, 1)) * 4, rtol=1e-5)
    monkeypatch.setattr(cw, "THREADS", 1)
    np.testing.assert_array_equal(np.asarray(jax.jit(cw.matmul_tn)(a, b)), ours)


def test_matmul_tn_refuses_bad_operands():
    need_native_kernels()
    with pytest.raises(ValueError, match="conv_weight_grad_cpu.py.*matmul_tn.*\\(E, K, M\\)"):
        cw.matmul_tn(jnp.zeros((1, 8, 4), jnp.float32), jnp.zeros((1, 7, 4), jnp.float32))
    with pytest.raises(ValueError, match="float32"):
        cw.matmul_tn(jnp.zeros((1, 8, 4), jnp.float16), jnp.zeros((1, 8, 4), jnp.float16))
    with pytest.raises(ValueError, match="matmul_tn"):
        cw.matmul_tn(jnp.zeros((8, 4), jnp.float32), jnp.zeros((8, 4), jnp.float32))


def test_kernel_refuses_inconsistent_shapes():
    need_native_kernels()
    x = jnp.zeros((1, 8, 8, 4), jnp.float32)
    with pytest.raises(ValueError, match="conv_weight_grad_cpu.py"):
        cw.conv_weight_grad(x, jnp.zeros((1, 7, 8, 2), jnp.float32), (3, 3), (1, 1), ((1, 1), (1, 1)))
    with pytest.raises(ValueError, match="float32"):
        cw.conv_weight_grad(x.astype(jnp.float16), jnp.zeros((1, 8, 8, 2), jnp.float16), (3, 3), (1, 1),
                            ((1, 1), (1, 1)))
    with pytest.raises(ValueError, match="symmetric"):
        cw.conv_weight_grad(x, jnp.zeros((1, 7, 7, 2), jnp.float32), (3, 3), (1, 1), ((0, 1), (0, 1)))


def _custom_calls(fn, *args) -> str:
    return jax.jit(fn).lower(*args).as_text()


def test_layers_route_float32_weight_gradients_to_the_kernel():
    """nnx-style convolutions in float32 get their weight gradient from the kernel (same values as XLA's,
    same forward bits, XLA's input gradient); disabled() or float64 give XLA's own program back."""
    need_native_kernels()
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 9, 12, 24)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 24, 40)) / 15, jnp.float32)
    dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
    for strides in ((1, 1), (2, 2)):
        ours = lambda x, w: layers.conv_general_dilated(x, w, strides, ((1, 1), (1, 1)), dimension_numbers=dn)  # noqa: E731
        ref = lambda x, w: jax.lax.conv_general_dilated(x, w, strides, ((1, 1), (1, 1)), dimension_numbers=dn)  # noqa: E731
        out, vjp = jax.vjp(ours, x, w)
        dy = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
        gx, gw = vjp(dy)
        rout, rvjp = jax.vjp(ref, x, w)
        rx, rw = rvjp(dy)
        np.testing.assert_array_equal(out, rout)
        np.testing.assert_array_equal(gx, rx)
        np.testing.assert_allclose(gw, rw, atol=1e-4, rtol=1e-5)
        grad = lambda x, w: jax.grad(lambda w_: jnp.sum(ours(x, w_) ** 2))(w)  # noqa: E731
        assert cw.TARGET in _custom_calls(grad, x, w)
        with cw.disabled():
            assert not cw.available()
            assert cw.TARGET not in _custom_calls(lambda x, w: jax.grad(lambda w_: jnp.sum(ours(x, w_) ** 2))(w), x, w)
        assert cw.available()
    with jax.enable_x64(True):
        x64, w64 = jnp.asarray(x, jnp.float64), jnp.asarray(w, jnp.float64)
        text = _custom_calls(lambda x, w: jax.grad(lambda w_: jnp.sum(layers.conv_general_dilated(
            x, w_, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn) ** 2))(w), x64, w64)
        assert cw.TARGET not in text


def test_layers_route_1x1_convolutions_and_dense_layers_to_the_kernel():
    """1x1 convolutions (stride 1 and 2) and ``layers.dot_general`` on NHWC features (what the attention's
    ``nnx.Linear`` layers call) take a native weight gradient (stride 1: matmul_tn, stride 2: the
    convolution kernel): XLA's forward bits (and, for the
    convolutions, input gradient bits; the dense layer's comes from the dense kernel), the weight gradient
    to float tolerance; other operands (not NHWC, float64) go to lax unchanged."""
    need_native_kernels()
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(2, 7, 10, 24)), jnp.float32)
    w1 = jnp.asarray(rng.normal(size=(1, 1, 24, 40)) / 5, jnp.float32)
    dn = jax.lax.conv_dimension_numbers(x.shape, w1.shape, ("NHWC", "HWIO", "NHWC"))
    cases = [(lambda x, w, s=s: layers.conv_general_dilated(x, w, s, ((0, 0), (0, 0)), dimension_numbers=dn),
              lambda x, w, s=s: jax.lax.conv_general_dilated(x, w, s, ((0, 0), (0, 0)), dimension_numbers=dn),
              w1) for s in ((1, 1), (2, 2))]
    dims = (((3,), (0,)), ((), ()))
    cases.append((lambda x, w: layers.dot_general(x, w, dims), lambda x, w: jax.lax.dot_general(x, w, dims),
                  w1[0, 0]))
    for i, (ours, ref, w) in enumerate(cases):
        out, vjp = jax.vjp(ours, x, w)
        dy = jnp.asarray(rng.normal(size=out.shape), jnp.float32)
        (gx, gw), (rout, rvjp) = vjp(dy), jax.vjp(ref, x, w)
        rx, rw = rvjp(dy)
        np.testing.assert_array_equal(out, rout)
        if i < 2:
            np.testing.assert_array_equal(gx, rx)
        else:  # the dense layer's input gradient is native.dense.cc's (dy @ w.T): float tolerance
            np.testing.assert_allclose(gx, rx, atol=1e-5, rtol=1e-5)
            assert layers.DENSE_TARGET in _custom_calls(lambda x, w: jax.grad(lambda x_: jnp.sum(ours(x_, w) ** 2))(x), x, w)
        np.testing.assert_allclose(gw, rw, atol=1e-4, rtol=1e-5)
        target = cw.TARGET if i == 1 else cw.MATMUL_TN_TARGET
        assert target in _custom_calls(lambda x, w: jax.grad(lambda w_: jnp.sum(ours(x, w_) ** 2))(w), x, w)
    # a (B, L, C) operand is not NHWC, float64 is not the kernel's: lax's own program
    x3 = x.reshape(2, 70, 24)
    dims3 = (((2,), (0,)), ((), ()))
    for target in (cw.TARGET, cw.MATMUL_TN_TARGET):
        assert target not in _custom_calls(
            lambda x, w: jax.grad(lambda w_: jnp.sum(layers.dot_general(x, w_, dims3) ** 2))(w), x3, w1[0, 0])
        with jax.enable_x64(True):
            x64, w64 = jnp.asarray(x, jnp.float64), jnp.asarray(w1[0, 0], jnp.float64)
            assert target not in _custom_calls(
                lambda x, w: jax.grad(lambda w_: jnp.sum(layers.dot_general(x, w_, dims) ** 2))(w), x64, w64)


def test_disabled_by_environment_falls_back_to_xla():
    """EMATCH_JAX_NATIVE=0: no kernel, and the layers' gradients still come (from XLA)."""
    code = (
        "import jax, jax.numpy as jnp\n"
        "from ematch_jax.model import conv_weight_grad_cpu as cw, layers\n"
        "assert not cw.available() and 'EMATCH_JAX_NATIVE=0' in cw.unavailable_reason()\n"
        "x = jnp.ones((1, 6, 6, 4)); w = jnp.ones((3, 3, 4, 8))\n"
        "dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ('NHWC', 'HWIO', 'NHWC'))\n"
        "f = lambda w: jnp.sum(layers.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=dn))\n"
        "assert cw.TARGET not in jax.jit(jax.grad(f)).lower(w).as_text()\n"
        "print(float(jax.grad(f)(w)[1, 1, 0, 0]))\n")
    env = dict(os.environ, EMATCH_JAX_NATIVE="0", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert float(done.stdout.split()[-1]) == 36.0  # every output pixel sees x's centre tap


def test_build_failure_is_reported_not_raised(tmp_path, monkeypatch):
    """A compiler that fails leaves the kernel unavailable with the reason, and a warning, not an error."""
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setenv("EMATCH_JAX_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("CXX", "false")
    monkeypatch.setattr(native, "instruction_set", lambda: "avx2")
    monkeypatch.setattr(native, "_compiler", lambda: "/bin/false")
    with pytest.warns(RuntimeWarning, match="not used"):
        assert not cw.available()
    assert "failed" in cw.unavailable_reason()
    assert not list((tmp_path / "cache").glob("*.so"))  # nothing half-written left behind
