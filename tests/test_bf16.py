"""bfloat16 compute (``model.dtype='bfloat16'``) against float32 on the release's fixture inputs.

The paper (compat ``'official'``) network with the fixture's weights (``official/weights.pth``) runs the
fixture's inputs (``official/parity.npz``: batch 2, 64x96) in eval mode (the inference output) twice, with
``dtype='float32'`` and with ``dtype='bfloat16'`` (parameters stay float32; activations, convolutions and
matmuls in bfloat16; the output float32), on the plain XLA ``Ops()`` (what a GPU runs). Bounds:

- flow: mean end-point error between the two <= 1.75 px, max <= 16.5 px;
- disparity: mean absolute difference <= 1.5 px, max <= 16.5 px.

The weights are random, a network that amplifies rounding, and bfloat16 rounding also depends on how XLA
fuses the program (the TRN as a loop, ``scan_unroll=False``, rounds differently): the bounds leave about twice
the differences measured, which ``pytest -s`` prints. The float32 run is also checked against the release's
float32 output (1e-2 px, as ``test_parity.py``), so the bound holds against the release too.

One compilation per task and dtype of the paper network, about 2 minutes of CPU time in all: ``fullsize`` and
``slow`` (both run in the default suite). ``pytest -s`` prints the measured differences.
"""
from __future__ import annotations

import numpy as np
import pytest

CASES = [("flow", "flow_v0", "flow_v1", "flow"), ("disparity", "disp_left", "disp_right", "disp")]
BOUNDS = {"flow": {"mean": 1.75, "max": 16.5}, "disparity": {"mean": 1.5, "max": 16.5}}
TOL_F32 = 1e-2  # the float32 run against the release's float32 output (test_parity.py)


@pytest.fixture(scope="module")
def official(official_weights_path):
    from ematch_jax.io.official import infer_config, state_dict_to_params
    from ematch_jax.io.torch_pth import load_state_dict

    sd = load_state_dict(official_weights_path)
    cfg = infer_config(sd)
    return cfg, state_dict_to_params(sd, cfg)


def _infer(cfg, params, v0, v1, task):
    """The eval-mode forward (inference output) of ``EMatch(cfg, ops=Ops())`` on NHWC float32 inputs."""
    import jax
    from flax import nnx

    from ematch_jax.model import EMatch, Ops, forward

    graphdef, _ = nnx.split(nnx.eval_shape(lambda: EMatch(cfg, ops=Ops(), rngs=nnx.Rngs(0))), nnx.Param)
    fn = jax.jit(lambda p, a, b: forward(graphdef, p, a, b, task=task, train=False))
    return np.asarray(jax.block_until_ready(fn(params, v0, v1)))


def differences(task: str, a: np.ndarray, b: np.ndarray) -> dict:
    """Mean and max per-pixel difference: end-point error for flow (``(..., 2)``), absolute for disparity."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    d = np.linalg.norm(a - b, axis=-1) if task == "flow" else np.abs(a - b)
    return {"mean": float(d.mean()), "max": float(d.max())}


@pytest.mark.fullsize
@pytest.mark.slow
@pytest.mark.parametrize("task,a,b,key", CASES, ids=[c[0] for c in CASES])
def test_bfloat16_within_bound_of_float32(official, parity_npz, task, a, b, key):
    import jax.numpy as jnp

    cfg, params = official
    assert cfg.dtype == "float32"
    v0, v1 = (jnp.asarray(np.transpose(parity_npz[x], (0, 2, 3, 1)), jnp.float32) for x in (a, b))
    out32 = _infer(cfg, params, v0, v1, task)
    out16 = _infer(cfg.replace(dtype="bfloat16"), params, v0, v1, task)
    assert out32.dtype == np.float32 and out16.shape == out32.shape
    assert np.all(np.isfinite(out16))
    ref = parity_npz[f"{key}_eval"]
    ref = np.transpose(ref, (0, 2, 3, 1)) if task == "flow" else ref
    err32 = float(np.abs(out32 - ref).max())
    assert err32 < TOL_F32, f"{task}: float32 against the release's output: {err32} px"
    assert np.abs(ref).max() > 10  # the fixture is not trivially small

    diff = differences(task, out16, out32)
    vs_release = differences(task, out16, ref)
    scale = differences(task, out32, np.zeros_like(out32))["mean"]
    what = "EPE" if task == "flow" else "abs. difference"
    print(f"\n{task}: bfloat16 vs float32 {what} mean {diff['mean']:.4f} px, max {diff['max']:.4f} px "
          f"(bound {BOUNDS[task]['mean']} / {BOUNDS[task]['max']}); vs the release's float32 output mean "
          f"{vs_release['mean']:.4f}, max {vs_release['max']:.4f}; float32 vs release max {err32:.2e} px; "
          f"mean output magnitude {scale:.2f} px")
    assert diff["mean"] > 0  # bfloat16 compute really ran (a float32 run would agree to ~1e-6)
    for stat in ("mean", "max"):
        assert diff[stat] <= BOUNDS[task][stat], (
            f"{task}: bfloat16 differs from float32 by {stat} {diff[stat]:.4f} px (bound {BOUNDS[task][stat]})")


@pytest.mark.quick
def test_differences_are_end_point_errors_for_flow_and_absolute_for_disparity():
    """The bound's measure: per-pixel end-point error of ``(..., 2)`` flows, absolute difference of disparities."""
    a = np.zeros((1, 2, 2, 2), np.float32)
    b = a.copy()
    b[0, 0, 0] = (3.0, 4.0)  # one pixel 5 px away
    assert differences("flow", a, b) == {"mean": 1.25, "max": 5.0}
    assert differences("disparity", a[..., 0], b[..., 0]) == {"mean": 0.75, "max": 3.0}
