"""Optimiser: PyTorch OneCycleLR (cos) values, AdamW + clipping against a NumPy transcription of PyTorch's update."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ematch_jax.train.optim import make_optimizer, onecycle_schedule, release_total_steps


def _torch_onecycle(step, total, max_lr, pct_start, div=25.0, final_div=1e4):
    """PyTorch's OneCycleLR.get_lr (three_phase=False, cos), transcribed in plain Python."""
    initial = max_lr / div
    phases = [(float(pct_start * total) - 1, initial, max_lr), (total - 1, max_lr, initial / final_div)]
    start = 0
    for i, (end, lo, hi) in enumerate(phases):
        if step <= end or i == len(phases) - 1:
            pct = (step - start) / (end - start)
            return hi + (lo - hi) / 2.0 * (math.cos(math.pi * pct) + 1)
        start = end


@pytest.mark.quick
@pytest.mark.parametrize("total,pct", [(410_000, 0.01), (160_000, 0.0), (300, 0.05), (1000, 0.3)])
def test_onecycle_matches_pytorch_formula(total, pct):
    sched = onecycle_schedule(total, 3e-4, pct_start=pct)
    steps = sorted({0, 1, 2, int(pct * total) - 1, int(pct * total), int(pct * total) + 1, total // 2, total - 2, total - 1} - {-1})
    got = np.asarray([float(sched(s)) for s in steps])
    want = np.asarray([_torch_onecycle(s, total, 3e-4, pct) for s in steps])
    np.testing.assert_allclose(got, want, rtol=2e-5)


@pytest.mark.quick
def test_onecycle_landmarks_and_unified_pairs():
    sched = onecycle_schedule(1000, 1e-3, pct_start=0.1)
    assert float(sched(0)) == pytest.approx(1e-3 / 25)
    assert float(sched(99)) == pytest.approx(1e-3)  # peak at pct*total - 1, as PyTorch
    assert float(sched(999)) == pytest.approx(1e-3 / 25 / 1e4, rel=1e-3)
    # stage 2 (pct_start 0): no warm-up, the first step is already (almost) the peak
    s2 = onecycle_schedule(160_000, 1e-5, pct_start=0.0)
    assert float(s2(0)) == pytest.approx(1e-5, rel=1e-6) and float(s2(0)) < 1e-5
    # unified: the schedule advances once per pair of updates
    su = onecycle_schedule(1000, 1e-3, pct_start=0.1, updates_per_step=2)
    assert float(su(10)) == float(su(11)) == pytest.approx(float(sched(5)))
    assert release_total_steps(400_000, "flow") == 410_000 and release_total_steps(400_000, "unified") == 420_000


def _torch_adamw_clip(params, grads_seq, lrs, wd=0.01, clip=1.0, b1=0.9, b2=0.999, eps=1e-8):
    """PyTorch clip_grad_norm_ + AdamW, transcribed in NumPy (clip coefficient without PyTorch's +1e-6)."""
    p = {k: v.astype(np.float64).copy() for k, v in params.items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v2 = {k: np.zeros_like(v) for k, v in p.items()}
    for t, (g, lr) in enumerate(zip(grads_seq, lrs), start=1):
        norm = math.sqrt(sum(float((x.astype(np.float64) ** 2).sum()) for x in g.values()))
        coef = min(1.0, clip / norm)
        for k in p:
            gk = g[k] * coef
            p[k] *= 1 - lr * wd
            m[k] = b1 * m[k] + (1 - b1) * gk
            v2[k] = b2 * v2[k] + (1 - b2) * gk * gk
            denom = np.sqrt(v2[k]) / math.sqrt(1 - b2**t) + eps
            p[k] -= lr / (1 - b1**t) * m[k] / denom
    return p


def test_adamw_with_clipping_matches_pytorch_update():
    rng = np.random.default_rng(0)
    params = {"w": rng.normal(size=(3, 4)).astype(np.float32), "b": rng.normal(size=(4,)).astype(np.float32)}
    grads_seq = [{k: (rng.normal(size=v.shape) * s).astype(np.float32) for k, v in params.items()} for s in (0.1, 3.0, 0.5, 10.0)]
    sched = onecycle_schedule(20, 1e-2, pct_start=0.2)
    tx = make_optimizer(sched, weight_decay=0.01, grad_clip=1.0)
    p = jax.tree.map(jnp.asarray, params)
    st = tx.init(p)
    for g in grads_seq:
        u, st = tx.update(jax.tree.map(jnp.asarray, g), st, p)
        p = jax.tree.map(lambda a, b: a + b, p, u)
    want = _torch_adamw_clip(params, grads_seq, [float(sched(i)) for i in range(4)])
    for k in params:
        np.testing.assert_allclose(np.asarray(p[k]), want[k], rtol=1e-5, atol=1e-6)
