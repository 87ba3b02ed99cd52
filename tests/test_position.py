"""Sine position encoding against an independent loop implementation of DETR's recipe."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ematch_jax.model.position import add_position, numpy_sin_cos, sine_position_encoding


def encoding_loops(h, w, f, temperature=10000):
    out = np.zeros((h, w, 2 * f))
    for r in range(h):
        for c in range(w):
            ay = (r + 1) / (h + 1e-6) * 2 * math.pi
            ax = (c + 1) / (w + 1e-6) * 2 * math.pi
            for i in range(f):
                dim_t = temperature ** (2 * (i // 2) / f)
                trig = math.sin if i % 2 == 0 else math.cos
                out[r, c, i] = trig(ay / dim_t)          # pos_y first
                out[r, c, f + i] = trig(ax / dim_t)      # then pos_x
    return out


@pytest.mark.quick
def test_encoding_matches_loops():
    with jax.enable_x64(True):
        pe = jax.jit(lambda: sine_position_encoding(3, 5, num_pos_feats=8, dtype=jnp.float64))()
        chex.assert_shape(pe, (3, 5, 16))
        chex.assert_type(pe, jnp.float64)
        np.testing.assert_allclose(pe, encoding_loops(3, 5, 8), atol=1e-12)
    pe32 = jax.jit(lambda: sine_position_encoding(4, 6, sin_cos=numpy_sin_cos))()
    chex.assert_shape(pe32, (4, 6, 128))
    chex.assert_type(pe32, jnp.float32)
    np.testing.assert_allclose(pe32, encoding_loops(4, 6, 64), atol=2e-6)
    # float32 as the release forms it (IEEE float32 arguments), then correctly rounded trig
    f32 = np.float32
    arg = (f32(3) / (f32(4) + f32(1e-6)) * f32(2 * math.pi)) / (f32(10000) ** (f32(2) * f32(2) / f32(64)))
    assert pe32[2, 0, 4] == f32(math.sin(float(f32(arg))))
    assert pe32[2, 0, 5] == f32(math.cos(float(f32(arg))))
    # first two channels of the first row: sin and cos of the same angle
    a = 1 / (4 + 1e-6) * 2 * math.pi
    np.testing.assert_allclose(pe32[0, 3, :2], [math.sin(a), math.cos(a)], atol=1e-6)


@pytest.mark.quick
@pytest.mark.parametrize("splits", [1, 2])
def test_add_position_windows(splits):
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        feat = rng.normal(size=(2, 4, 6, 8))
        out = jax.jit(add_position, static_argnums=1)(jnp.asarray(feat), splits)
        chex.assert_type(out, jnp.float64)
        # the release computes the encoding in float32 even in float64 runs
        pe = np.asarray(encoding_loops(4 // splits, 6 // splits, 4).astype(np.float32), np.float64)
        for wy in range(splits):
            for wx in range(splits):
                hs, ws = 4 // splits, 6 // splits
                win = slice(wy * hs, (wy + 1) * hs), slice(wx * ws, (wx + 1) * ws)
                np.testing.assert_allclose(out[:, win[0], win[1]] - feat[:, win[0], win[1]],
                                           np.broadcast_to(pe, (2,) + pe.shape),
                                           atol=3e-6)
        exact = jax.jit(lambda f: add_position(f, splits, encoding_dtype=jnp.float64))(jnp.asarray(feat))
        np.testing.assert_allclose(exact[:, :4 // splits, :6 // splits] - feat[:, :4 // splits, :6 // splits],
                                   np.broadcast_to(encoding_loops(4 // splits, 6 // splits, 4), (2, 4 // splits, 6 // splits, 8)),
                                   atol=1e-12)
    with pytest.raises(ValueError, match="divisible"):
        add_position(jnp.zeros((1, 6, 6, 8)), 4)


def test_trig_modes():
    """MKL's tables (PyTorch's CPU sines, ``kernels.mkl.vml_sin_cos_f32``) and the correctly rounded ones
    (``numpy_sin_cos``) differ by at most one ulp; ``cpu_ops()`` takes MKL's where it loads, ``Ops()`` the
    correctly rounded ones; the model's ``position_trig='auto'`` takes its ops' ``sin_cos``, ``'numpy'`` the
    correctly rounded ones, and ``'mkl'`` without MKL's ``sin_cos`` (or without MKL) is a clear error."""
    import dataclasses

    from flax import nnx

    from ematch_jax.kernels import cpu_ops, cpu_ops_unavailable_reason
    from ematch_jax.kernels import mkl as _mkl
    from ematch_jax.model import EMatch, get_config
    from ematch_jax.model.ops import Ops

    ref = np.asarray(sine_position_encoding(48, 64))
    np.testing.assert_array_equal(np.asarray(sine_position_encoding(48, 64, sin_cos=numpy_sin_cos)), ref)
    assert Ops().sin_cos is numpy_sin_cos
    kernels = cpu_ops_unavailable_reason() is None
    build = lambda trig, ops: nnx.eval_shape(  # noqa: E731
        lambda: EMatch(get_config("tiny", position_trig=trig), ops=ops, rngs=nnx.Rngs(0)))
    mkl_ops = dataclasses.replace(Ops(), sin_cos=_mkl.vml_sin_cos_f32)
    if _mkl.mkl_available():
        if kernels:
            assert cpu_ops().sin_cos is _mkl.vml_sin_cos_f32
        mkl = np.asarray(sine_position_encoding(48, 64, sin_cos=_mkl.vml_sin_cos_f32))
        ulps = np.abs(mkl.view(np.int32).astype(np.int64) - ref.view(np.int32).astype(np.int64))
        assert ulps.max() == 1 and 0.005 < (ulps > 0).mean() < 0.2, ((ulps > 0).mean(), ulps.max())
        s, c = _mkl.vml_sin_cos_f32(np.float32([0.0, np.pi / 2, 1e-3]))
        np.testing.assert_allclose(s, np.sin(np.float32([0.0, np.pi / 2, 1e-3])), rtol=1e-7)
        np.testing.assert_allclose(c, np.cos(np.float32([0.0, np.pi / 2, 1e-3])), rtol=1e-7)
        assert build("mkl", mkl_ops)._sin_cos is _mkl.vml_sin_cos_f32
        assert build("auto", mkl_ops)._sin_cos is _mkl.vml_sin_cos_f32
        assert build("numpy", mkl_ops)._sin_cos is numpy_sin_cos
    assert build("auto", Ops())._sin_cos is numpy_sin_cos
    with pytest.raises(ValueError, match="position_trig='mkl' needs Ops whose sin_cos is MKL's"):
        build("mkl", Ops())
    missing = (None, "no libmkl_rt found (pip install mkl, or set EMATCH_MKL_RT)")
    real = _mkl._load
    try:
        _mkl._load = lambda: missing
        if kernels:  # the release's tables where MKL loads, else the correctly rounded ones
            assert cpu_ops().sin_cos is numpy_sin_cos
        with pytest.raises(_mkl.MKLUnavailableError, match="pip install mkl"):
            sine_position_encoding(4, 4, sin_cos=_mkl.vml_sin_cos_f32)
    finally:
        _mkl._load = real


@pytest.mark.quick
def test_config_position_trig():
    from ematch_jax.model import get_config

    assert get_config("tiny").position_trig == "auto"
    with pytest.raises(ValueError, match="position_trig"):
        get_config("tiny", position_trig="sleef")
