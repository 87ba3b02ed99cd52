"""Parity of the JAX EMatch (compat mode) with the released PyTorch network on the shared fixture.

The fixture (``official/parity.npz``, ``official/weights.pth``) holds the release's 8 training
predictions and its inference output for both tasks, in float32 and float64, for the unified
model with random weights. One jitted training-mode forward per task and dtype checks all 8
predictions, and its last one against the release's inference output; in float32 the eval-mode
program (``train=False``) is also run and checked against that output, for both tasks.

Tolerances. float32: 1e-2 px (the release's own float32 run differs from its float64 run by up to
3e-3 px). float64: 3e-6 px. The release pins its position encoding to float32 even in float64
(``cumsum(dtype=float32)``), and this random-weight network amplifies one-ulp changes of those float32
tables a lot: with correctly rounded sines and cosines (``position_trig='numpy'``, 1 ulp off PyTorch's in
~4% of the entries) the float64 error is flow 1.4e-6 px (scale 0) / 1.7e-5 px (scale 1), disparity
3.3e-6 / 1.1e-5. PyTorch's CPU kernels compute them with MKL's vector math; ``position_trig='mkl'``
calls the same library and reaches flow 9.9e-7 px, disparity 7.4e-7 px (1e-12 px at the first
prediction). MKL comes with the test extra on x86-64; without it the float64 test checks the
correctly rounded tables at 3e-5 px, and fails under ``CI=true``.

Every check runs with both operation sets the model can be built with: ``Ops()`` (plain XLA) and
``ematch_jax.kernels.cpu_ops()`` (the native CPU kernels, Winograd, chunked attention; skipped where they
cannot run, a failure under ``CI=true``), same tolerances.
"""
from __future__ import annotations

import dataclasses
import os

import numpy as np
import pytest

TOL_F32 = 1e-2
TOL_F64 = 3e-6          # with MKL's tables (the release's, bit for bit)
TOL_F64_NUMPY = 3e-5    # with correctly rounded tables
CASES = [("flow", "flow_v0", "flow_v1", "flow"), ("disparity", "disp_left", "disp_right", "disp")]
OPS = ["xla", "cpu"]


def _ops(name, options=None):
    """``Ops()`` for ``'xla'``; ``cpu_ops(options)`` for ``'cpu'`` (skipped where the kernels cannot run)."""
    from ematch_jax.model.ops import Ops

    if name == "xla":
        return Ops()
    from conftest import need_native_kernels

    from ematch_jax.kernels import CpuOptions, cpu_ops

    options = CpuOptions() if options is None else options
    need_native_kernels(options)
    return cpu_ops(options)


@pytest.fixture(scope="module")
def official(official_weights_path):
    from ematch_jax.io.official import infer_config, state_dict_to_params
    from ematch_jax.io.torch_pth import load_state_dict

    sd = load_state_dict(official_weights_path)
    cfg = infer_config(sd)
    return sd, cfg, state_dict_to_params(sd, cfg)


def test_param_counts():
    from flax import nnx

    from ematch_jax.model import EMatch, count_params, get_config

    for tasks, n in [(("flow", "disparity"), 9_215_368), (("flow",), 6_720_904), (("disparity",), 6_714_632)]:
        model = nnx.eval_shape(lambda: EMatch(get_config("paper", tasks=tasks), rngs=nnx.Rngs(0)))
        assert count_params(nnx.state(model, nnx.Param)) == n, tasks


@pytest.mark.quick
def test_infer_config_of_release(official):
    sd, cfg, _ = official
    from ematch_jax.model import get_config

    assert cfg == get_config("paper", compat="official")


def _run(cfg, params, parity, a, b, task, x64, ops, train=True):
    """The model's predictions on the fixture's inputs: every training prediction (``train``), or the
    inference output (``train=False``, the model's own eval mode)."""
    import jax
    import jax.numpy as jnp
    from flax import nnx

    from ematch_jax.model import EMatch, forward

    dt = jnp.float64 if x64 else jnp.float32
    graphdef, _ = nnx.split(nnx.eval_shape(lambda: EMatch(cfg, ops=ops, rngs=nnx.Rngs(0))), nnx.Param)
    fn = jax.jit(lambda p, x0, x1: forward(graphdef, p, x0, x1, task=task, train=train))
    nhwc = lambda x: jnp.asarray(np.transpose(parity[x], (0, 2, 3, 1)), dt)
    out = np.asarray(fn(params, nhwc(a), nhwc(b)))
    assert out.dtype == np.dtype(dt)
    return out


def _check(out, parity, key, task, suffix, tol):
    ref = parity[f"{key}_train_preds{suffix}"]
    ref_eval = parity[f"{key}_eval{suffix}"]
    if task == "flow":
        ref = np.transpose(ref, (0, 1, 3, 4, 2))
        ref_eval = np.transpose(ref_eval, (0, 2, 3, 1))
    assert out.shape == ref.shape
    assert np.all(np.isfinite(out))
    err = np.abs(out - ref).reshape(len(ref), -1).max(axis=1)
    assert np.all(err < tol), f"{task}{suffix}: max error per prediction {err} (tolerance {tol})"
    assert np.abs(out[-1] - ref_eval).max() < tol
    assert np.abs(ref).max() > 10  # the fixture is not trivially small


@pytest.mark.slow
@pytest.mark.parametrize("ops_name", OPS)
@pytest.mark.parametrize("task,a,b,key", CASES, ids=[c[0] for c in CASES])
def test_parity_float32(official, parity_npz, task, a, b, key, ops_name):
    _, cfg, params = official
    ops = _ops(ops_name)
    # 'highest': no TF32 when this runs on a GPU (no effect on CPU)
    out = _run(cfg.replace(precision="highest"), params, parity_npz, a, b, task, x64=False, ops=ops)
    _check(out, parity_npz, key, task, "", TOL_F32)
    # the eval-mode program (train=False: the last prediction only) against the release's eval output
    ref_eval = parity_npz[f"{key}_eval"]
    ref_eval = np.transpose(ref_eval, (0, 2, 3, 1)) if task == "flow" else ref_eval
    out_eval = _run(cfg.replace(precision="highest"), params, parity_npz, a, b, task, x64=False, ops=ops, train=False)
    assert out_eval.shape == ref_eval.shape
    err = float(np.abs(out_eval - ref_eval).max())
    assert err < TOL_F32, f"{task} eval mode: max error {err} (tolerance {TOL_F32})"


@pytest.mark.slow
@pytest.mark.parametrize("task,a,b,key", CASES[:1], ids=[c[0] for c in CASES[:1]])
def test_parity_float32_winograd_everywhere(official, parity_npz, task, a, b, key):
    """Every 3x3 stride-1 convolution by Winograd F(2x2, 3x3) (``cpu_ops`` with every threshold 0), as the
    paper-size shapes run their large ones (the fixture's are below the thresholds): the release's outputs to
    the same tolerance. Flow only, to keep the suite short: the disparity model has the same convolutions
    (measured: 2.8e-3 px)."""
    from ematch_jax.kernels import CpuOptions, winograd

    options = CpuOptions(winograd_min_pixels=0, winograd_min_channels=0, winograd_weight_grad_min_pixels=0,
                         winograd_weight_grad_min_channels=0)
    ops = _ops("cpu", options)
    assert winograd.pays((1, 2, 2, 1), (3, 3, 1, 1), ops.conv.options) == (True, True)
    _, cfg, params = official
    out = _run(cfg.replace(precision="highest"), params, parity_npz, a, b, task, x64=False, ops=ops)
    _check(out, parity_npz, key, task, "", TOL_F32)


@pytest.mark.slow
@pytest.mark.fullsize
@pytest.mark.parametrize("ops_name", OPS)
@pytest.mark.parametrize("task,a,b,key", CASES, ids=[c[0] for c in CASES])
def test_parity_float64(official, parity_npz, task, a, b, key, ops_name):
    """float64 within 3e-6 px with the release's (MKL's) position tables: ``Ops()`` given MKL's ``sin_cos``, or
    ``cpu_ops()`` (which takes MKL's where it loads); without MKL the correctly rounded tables at 3e-5 px."""
    import jax

    from ematch_jax.kernels.mkl import _load, mkl_available, vml_sin_cos_f32

    _, cfg, params = official
    ops = _ops(ops_name)
    if mkl_available():
        trig, tol = "mkl", TOL_F64
        if ops_name == "xla":
            ops = dataclasses.replace(ops, sin_cos=vml_sin_cos_f32)
        assert ops.sin_cos is vml_sin_cos_f32
    elif os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"float64 parity within {TOL_F64} px needs MKL (pip install mkl): {_load()[1]}")
    else:
        trig, tol = "numpy", TOL_F64_NUMPY
    with jax.enable_x64(True):
        params64 = jax.tree.map(lambda x: jax.numpy.asarray(x, jax.numpy.float64), params)
        out = _run(cfg.replace(dtype="float64", position_trig=trig), params64, parity_npz, a, b, task, x64=True,
                   ops=ops)
    _check(out, parity_npz, key, task, "_f64", tol)
