"""Winograd F(2x2, 3x3) convolutions (ematch_jax/kernels/winograd.py, ematch_jax/kernels/native/winograd.cc) against the
direct convolution and float64."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import need_native_kernels

from ematch_jax.kernels import CpuOptions, winograd
from ematch_jax.kernels.conv import CpuConv


@pytest.fixture(autouse=True)
def isa():
    return need_native_kernels()


def _rand(rng, *shape, scale=1.0):
    return jnp.asarray(rng.standard_normal(shape) * scale, jnp.float32)


def _reference_input_transform(x):
    """B^T d B of the stride-2 4x4 tiles by strided slices (XLA), the definition of the native kernel."""
    n, h, w, c = x.shape
    th, tw = h // 2, w // 2
    xp = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)))
    d = jnp.stack([jnp.stack([xp[:, a:a + 2 * th:2, b:b + 2 * tw:2] for b in range(4)]) for a in range(4)])
    bt = winograd.BT
    rows = [sum(float(bt[p, a]) * d[a] for a in range(4) if bt[p, a]) for p in range(4)]  # (4 b, n, th, tw, c)
    v = [[sum(float(bt[q, b]) * rows[p][b] for b in range(4) if bt[q, b]) for q in range(4)] for p in range(4)]
    return jnp.stack([v[p][q] for p in range(4) for q in range(4)]).reshape(16, n * th * tw, c)


def _direct(x, w):
    return jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        precision=jax.lax.Precision.HIGHEST)


@pytest.mark.parametrize("shape", [(1, 2, 2, 1), (2, 6, 8, 3), (1, 10, 4, 19), (3, 4, 6, 130), (1, 8, 12, 64)])
def test_input_transform_is_exact(shape, isa):
    """Adds and subtractions of the same four inputs in the same order: the same bits as XLA's, for channel
    counts with vector tails, one-tile images and several images."""
    x = _rand(np.random.default_rng(1), *shape)
    np.testing.assert_array_equal(np.asarray(winograd.input_transform(x, isa=isa)), np.asarray(_reference_input_transform(x)))


@pytest.mark.parametrize("shape", [(1, 2, 2, 1), (2, 6, 8, 3), (1, 10, 4, 19), (3, 4, 6, 130)])
def test_output_transform_transpose_is_exact(shape, isa):
    """The native transpose of the output transform: the same adds in the same order as its XLA definition,
    the same bits (zeros included: it negates, -0 for 0)."""
    n, h, w, c = shape
    rng = np.random.default_rng(6)
    dy = _rand(rng, n, h, w, c) * jnp.asarray(rng.random((n, h, w, c)) > 0.2, jnp.float32)
    ours, xla = winograd.output_transform_transpose(dy, isa=isa), winograd.output_transform_transpose_xla(dy)
    np.testing.assert_array_equal(np.asarray(ours), np.asarray(xla))
    np.testing.assert_array_equal(np.signbit(ours), np.signbit(xla))
    assert winograd.OUTPUT_TRANSPOSE_TARGET in str(jax.make_jaxpr(
        lambda t: winograd.output_transform_transpose(t, isa=isa))(dy))


def test_transforms_and_their_transposes(isa):
    """output_transform_transpose and kernel_transform_transpose are the transposes: <T a, b> = <a, T^T b>."""
    rng = np.random.default_rng(2)
    m, y = _rand(rng, 16, 2 * 3 * 4, 5), _rand(rng, 2, 6, 8, 5)
    lhs = jnp.vdot(winograd.output_transform(m, (2, 6, 8, 5)), y)
    np.testing.assert_allclose(lhs, jnp.vdot(m, winograd.output_transform_transpose(y, isa=isa)), rtol=1e-5)
    w, u = _rand(rng, 3, 3, 4, 7), _rand(rng, 16, 4, 7)
    np.testing.assert_allclose(jnp.vdot(winograd.kernel_transform(w), u),
                               jnp.vdot(w, winograd.kernel_transform_transpose(u)), rtol=1e-5)


@pytest.mark.parametrize("forward,weight_grad", [(True, True), (True, False), (False, True)])
@pytest.mark.parametrize("shape", [(2, 8, 6, 5, 7), (1, 12, 16, 40, 24), (1, 2, 4, 3, 130)])
def test_conv3x3_values_and_gradients_as_accurate_as_direct(shape, forward, weight_grad, isa):
    """Output, input gradient and kernel gradient against float64: within 3x the direct float32 convolution's
    error (plus a floor of 1e-6 of the largest value), with the Winograd or the direct forward and kernel
    gradient."""
    n, h, wd, ci, co = shape
    rng = np.random.default_rng(3)
    x, w = _rand(rng, n, h, wd, ci), _rand(rng, 3, 3, ci, co, scale=1 / np.sqrt(9 * ci))
    dy = _rand(rng, n, h, wd, co)
    options = CpuOptions(isa=isa)
    ours_y, ours_vjp = jax.vjp(lambda a, b: winograd.conv3x3(a, b, None, forward, weight_grad, options), x, w)
    ours = (ours_y, *ours_vjp(dy))
    direct_y, direct_vjp = jax.vjp(_direct, x, w)
    direct = (direct_y, *direct_vjp(dy))
    with jax.enable_x64(True):
        x64, w64, dy64 = (jnp.asarray(np.asarray(t), jnp.float64) for t in (x, w, dy))
        exact_y, exact_vjp = jax.vjp(_direct, x64, w64)
        exact = [np.asarray(t) for t in (exact_y, *exact_vjp(dy64))]
    for name, a, b, e in zip(("y", "dx", "dw"), ours, direct, exact):
        assert a.shape == e.shape and a.dtype == jnp.float32, name
        scale = np.abs(e).max()
        err_ours = np.abs(np.asarray(a, np.float64) - e).max() / scale
        err_direct = np.abs(np.asarray(b, np.float64) - e).max() / scale
        assert err_ours <= 3 * err_direct + 1e-6, (name, err_ours, err_direct)


@pytest.mark.quick
def test_bad_input_names_the_problem(isa):
    with pytest.raises(ValueError, match="winograd.py.*H and W even"):
        winograd.input_transform(jnp.zeros((1, 5, 4, 3), jnp.float32), isa=isa)
    with pytest.raises(ValueError, match="float32"):
        winograd.input_transform(jnp.zeros((1, 4, 4, 3), jnp.float16), isa=isa)
    with pytest.raises(ValueError, match="winograd.py.*H and W even"):
        winograd.output_transform_transpose(jnp.zeros((1, 4, 5, 3), jnp.float32), isa=isa)


def test_cpu_conv_chooses_winograd_where_it_pays(isa):
    """``CpuConv`` (``cpu_ops().conv``) runs F(2x2, 3x3) for float32 3x3 stride-1 'same' convolutions with enough
    pixels and channels (``CpuOptions``' thresholds) and even sizes (its forward's values: to rounding of the
    direct one), and the direct convolution elsewhere or with ``CpuOptions(winograd=False)``."""
    dn = ("NHWC", "HWIO", "NHWC")
    options = CpuOptions(isa=isa)

    def conv(x, w, strides=(1, 1), pads=((1, 1), (1, 1)), options=options):
        return CpuConv(options)(x, w, strides, pads, dimension_numbers=jax.lax.conv_dimension_numbers(x.shape, w.shape, dn))

    def uses_winograd(x, w, **kw):
        return winograd.TARGET in str(jax.make_jaxpr(lambda a, b: conv(a, b, **kw))(x, w))

    rng = np.random.default_rng(4)
    big, w = _rand(rng, 1, 96, 96, 48), _rand(rng, 3, 3, 48, 48, scale=0.05)
    assert winograd.pays(big.shape, w.shape, options) == (True, False)
    assert winograd.pays((1, 36, 48, 384), (3, 3, 384, 128), options) == (False, True)  # the kernel gradient at 1/8
    assert uses_winograd(big, w)
    np.testing.assert_allclose(conv(big, w), _direct(big, w), atol=2e-5)
    assert not uses_winograd(big, w, strides=(2, 2))
    assert not uses_winograd(big[:, :95], w)                        # odd height
    assert not uses_winograd(big[:, :8, :8], w)                     # few pixels
    assert not uses_winograd(big, _rand(rng, 3, 3, 48, 8))          # few channels
    assert not uses_winograd(big, w, options=CpuOptions(isa=isa, winograd=False))
    # thresholds 0: every even-sized 3x3 'same' convolution
    everywhere = CpuOptions(isa=isa, winograd_min_pixels=0, winograd_min_channels=0)
    assert uses_winograd(big[:, :8, :8], _rand(rng, 3, 3, 48, 8), options=everywhere)
