"""Value-level check of the refinement's correlation lookup in both ``compat`` modes.

The encoder is replaced by features whose answer is known: at each scale the second view is the
first shifted by an integer flow / disparity (sharp random unit vectors, so matching recovers the
shift to ~1e-6), and the refinement's update block is replaced by one whose update is a known
integer constant. The lookups the model makes are recorded through ``Ops.correlation`` (and returned
from one compiled forward per task holding both modes).

Corrected mode (spec, "Three quirks"): disparity is looked up at ``(x - d, y)``, flow at
``(x + u, y + v)``, and at scale 1, whose target is already warped by the upsampled coarse estimate
``base``, only the residual ``flow - base`` is looked up. So every lookup window is centred at the
true match offset by the refinement's own updates so far: the correlation peaks (at the
self-correlation ``|f0|^2 / sqrt(C)``) at a known channel. The release's mode looks disparity up at
``(x + d, y + d)`` and the full flow at scale 1 (the coarse part counted twice); flow at scale 0 is
the same in both modes.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

import ematch_jax.model.ematch as ematch_mod
from ematch_jax.model import EMatch, forward, get_config
from ematch_jax.model.correlation import local_correlation_lookup
from ematch_jax.model.ops import Ops

HW = 128                       # input; features 16x16 (scale 0) and 32x32 (scale 1)
C = 32                         # tiny config's feature channels
R = 4                          # corr radius: 81 channels, centre 40
K = 2                          # refinement iterations per scale
SELF = 900.0 / np.sqrt(C)      # |f0|^2 / sqrt(C) for features of norm 30

# Known answers. Scale 0: the match; each refinement iteration adds STEP; scale 1: the true
# displacement is base + RES with base = 2 * (scale-0 match + K * STEP), the upsampled coarse estimate.
CASES = {
    "disparity": dict(match0=np.array([2.0]), step=np.array([1.0]), res=np.array([1.0])),
    "flow": dict(match0=np.array([2.0, 1.0]), step=np.array([-1.0, 1.0]), res=np.array([1.0, -1.0])),
}
# interiors where every shifted / warped / upsampled quantity is free of border effects
INTERIOR = {0: (slice(4, 12), slice(4, 12)), 1: (slice(10, 22), slice(10, 22))}


def _sharp(rng, h, w):
    v = rng.normal(size=(1, h, w, C))
    return 30.0 * v / np.linalg.norm(v, axis=-1, keepdims=True)


def _shift(f0, disp, task):
    """Second view with ``f0(y, x) = f1(y + v, x + u)`` (flow) / ``left(x) = right(x - d)`` (disparity)."""
    if task == "disparity":
        return np.roll(f0, -int(disp[0]), axis=2)
    return np.roll(f0, (int(disp[1]), int(disp[0])), axis=(1, 2))


class _ConstantUpdate(nnx.Module):
    """Stands in for ``UpdateBlock``: ``(net, inp, corr, flow) -> (net, STEP)``."""

    def __init__(self, step):
        self.step = tuple(float(s) for s in step)

    def __call__(self, net, inp, corr, flow):
        return net, jnp.broadcast_to(jnp.asarray(self.step, flow.dtype), flow.shape)


def _lookups(task):
    """``{compat: [lookup of scale 0 iteration 0, ..., scale 1 iteration K-1]}``, each a dict of the
    lookup's ``f0``, ``coords`` and ``corr``; both modes in one compiled program."""
    case = CASES[task]
    base = 2 * (case["match0"] + K * case["step"])
    rng = np.random.default_rng(7)
    feats = []
    for scale, (h, disp) in enumerate([(HW // 8, case["match0"]), (HW // 4, base + case["res"])]):
        f0 = _sharp(rng, h, h)
        feats.append(jnp.asarray(np.concatenate([f0, _shift(f0, disp, task)]), jnp.float32))

    calls = []

    def recording_correlation(f0, f1, coords, *, radius):
        out = local_correlation_lookup(f0, f1, coords, radius=radius)
        calls.append(dict(f0=f0, coords=coords, corr=out))
        return out

    ops = dataclasses.replace(Ops(), correlation=recording_correlation)
    models = {}
    for compat in ("corrected", "official"):
        cfg = get_config("tiny", tasks=(task,), compat=compat, use_sca=False, num_refine=K, corr_radius=R)
        model = EMatch(cfg, ops=ops, rngs=nnx.Rngs(0))
        setattr(model, f"refine_{task}", _ConstantUpdate(case["step"]))   # delta = STEP exactly
        models[compat] = nnx.split(model)
    v = jnp.zeros((1, HW, HW, cfg.bins), jnp.float32)                     # unused: the encoder is replaced

    def lookups(params, feats):        # one compiled program (op by op it compiles ~350 small ones);
        out = {}                       # the features are arguments, not constants XLA would fold
        for compat, (graphdef, _) in models.items():
            calls.clear()
            with pytest.MonkeyPatch.context() as mp:
                mp.setattr(ematch_mod, "trn_encode", lambda *a, **k: feats)
                forward(graphdef, params[compat], v, v, task=task, train=False)
            out[compat] = list(calls)  # the traced lookups, returned from the same trace
        return out

    # XLA:CPU's backend optimisations would take most of this test's time; the numbers are the same
    fast_compile = jax.jit(lookups, compiler_options={"xla_backend_optimization_level": 0})
    out = jax.device_get(fast_compile({c: p for c, (_, p) in models.items()}, feats))
    assert all(len(calls) == 2 * K for calls in out.values())
    return out, base


def _grid(h):
    ys, xs = np.meshgrid(np.arange(h), np.arange(h), indexing="ij")
    return np.stack([xs, ys], axis=-1)[None].astype(np.float64)


def _vector(task, d):
    """Lookup displacement ``(dx, dy)`` of a displacement estimate in corrected mode."""
    return np.array([-d[0], 0.0]) if task == "disparity" else d


@pytest.mark.quick
@pytest.mark.parametrize("task", ["disparity", "flow"])
def test_corrected_lookup_is_at_the_true_match_residual_only_at_scale_1(task):
    case = CASES[task]
    out, base = _lookups(task)
    corrected, official = out["corrected"], out["official"]
    centre = 2 * R + 1
    for n, (cc, co) in enumerate(zip(corrected, official)):
        scale, k = divmod(n, K)
        sy, sx = INTERIOR[scale]
        h = cc["coords"].shape[1]
        # corrected: scale 0 looks the whole estimate up, scale 1 only the part beyond `base`
        est = (case["match0"] if scale == 0 else case["res"]) + k * case["step"]
        want = _grid(h) + _vector(task, est)
        np.testing.assert_allclose(cc["coords"][0, sy, sx], want[0, sy, sx], atol=1e-4,
                                   err_msg=f"{task} scale {scale} iteration {k}")
        # ... so the window is centred at the true match moved by the k updates: the peak channel
        # i*9 + j (sample at x + i - 4, y + j - 4) sits at -k*STEP, and holds |f0|^2 / sqrt(C)
        off = -k * _vector(task, case["step"])
        peak = int(R + off[0]) * centre + int(R + off[1])
        corr = cc["corr"][0, sy, sx]
        np.testing.assert_array_equal(corr.argmax(-1), peak)
        np.testing.assert_allclose(corr[..., peak], SELF, rtol=1e-4)
        norm2 = (cc["f0"][0, sy, sx] ** 2).sum(-1)
        np.testing.assert_allclose(norm2, 900.0, rtol=1e-4)

        # the release: disparity at (x + d, y + d); the full estimate (coarse part twice) at scale 1
        full = est + (base if scale == 1 else 0.0)
        quirk = np.array([full[0], full[0]]) if task == "disparity" else full
        np.testing.assert_allclose(co["coords"][0, sy, sx], (_grid(h) + quirk)[0, sy, sx], atol=1e-4)
        if task == "flow" and scale == 0:        # the one place the modes agree
            np.testing.assert_allclose(co["corr"], cc["corr"], rtol=1e-6, atol=1e-6)
        else:
            assert (np.abs(co["corr"][0, sy, sx][..., peak] - SELF) > 0.2 * SELF).all()
            assert np.abs(co["corr"][0, sy, sx] - corr).max() > 0.5 * SELF
