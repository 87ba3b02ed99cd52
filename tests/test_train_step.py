"""The pure train step: it learns, freezes the other task's head, skips non-finite updates, reports lr."""
from __future__ import annotations

import jax
import numpy as np
import pytest
from flax import nnx

from _train_standin import StandIn, forward
from ematch_jax.train.optim import make_optimizer, onecycle_schedule
from ematch_jax.train.sharding import make_mesh, put_batch
from ematch_jax.train.state import TrainState
from ematch_jax.train.step import frozen_mask, jit_train_step, make_train_step


def _batch(task, seed=0, b=2, h=16, w=16):
    rng = np.random.default_rng(seed)
    out = {
        "v0": rng.normal(size=(b, h, w, 15)).astype(np.float32),
        "v1": rng.normal(size=(b, h, w, 15)).astype(np.float32),
        "valid": rng.random((b, h, w)) > 0.2,
    }
    out[task] = rng.normal(size=(b, h, w, 2) if task == "flow" else (b, h, w)).astype(np.float32)
    return out


def _setup(updates, lr=1e-2):
    graphdef, params = nnx.split(StandIn(rngs=nnx.Rngs(0)))
    sched = onecycle_schedule(100, lr, pct_start=0.1, updates_per_step=len(updates))
    tx = make_optimizer(sched)
    step = make_train_step(graphdef, tx, updates=updates, apply_fn=forward, schedule=sched)
    mesh = make_mesh(1)
    state = TrainState.create(params, tx, seed=0)
    jitted, sh = jit_train_step(step, mesh, state)
    return jitted, jax.device_put(state, sh), mesh, sched


def _leaves(tree, pattern):
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_leaves_with_path(tree) if pattern in jax.tree_util.keystr(p)}


@pytest.mark.parametrize("task", ["flow", "disparity"])
def test_step_learns_and_reports(task):
    jitted, state, mesh, sched = _setup((task,))
    batch = put_batch(_batch(task), mesh)
    losses, lrs = [], []
    for _ in range(8):
        state, m = jitted(state, batch, jax.random.PRNGKey(0))
        losses.append(float(m[f"{task}/loss"]))
        lrs.append(float(m["lr"]))
    assert int(state.step) == 8
    assert losses[-1] < 0.7 * losses[0], losses
    np.testing.assert_allclose(lrs, [float(sched(i)) for i in range(8)], rtol=1e-6)
    assert all(np.isfinite(float(m[k])) for k in m)


def test_other_task_head_is_frozen_and_unified_updates_both():
    jitted, state, mesh, _ = _setup(("flow",))
    before_p = _leaves(state.params, "refine_disparity")
    assert before_p
    fb = put_batch(_batch("flow"), mesh)
    state, _ = jitted(state, fb, None)
    after_p = _leaves(state.params, "refine_disparity")
    for k in before_p:
        np.testing.assert_array_equal(before_p[k], after_p[k])  # no weight decay, no Adam step
    moved = _leaves(state.params, "refine_flow")
    assert any(np.abs(v).sum() > 0 for v in moved.values())
    mu = state.opt_state[1][0].mu
    assert all(np.all(v == 0) for v in _leaves(mu, "refine_disparity").values())
    assert any(np.any(v != 0) for v in _leaves(mu, "refine_flow").values())
    # unified: one flow and one disparity update per step, both heads move, lr advances once per step
    ju, su, mesh, sched = _setup(("flow", "disparity"))
    b = {"flow": put_batch(_batch("flow"), mesh), "disparity": put_batch(_batch("disparity", seed=1), mesh)}
    d0 = _leaves(su.params, "refine_disparity")
    f0 = _leaves(su.params, "refine_flow")
    su, m = ju(su, b, None)
    su, m = ju(su, b, None)
    assert int(su.step) == 2 and int(su.opt_state[1][0].count) == 4
    assert float(m["lr"]) == pytest.approx(float(sched(2)))
    assert {"flow/loss", "disparity/loss", "flow/epe", "disparity/epe"} <= set(m)
    assert all(np.any(_leaves(su.params, "refine_disparity")[k] != d0[k]) for k in d0)
    assert all(np.any(_leaves(su.params, "refine_flow")[k] != f0[k]) for k in f0)


@pytest.mark.quick
def test_nonfinite_update_is_skipped():
    jitted, state, mesh, _ = _setup(("flow",))
    bad = _batch("flow")
    bad["v0"][0, 0, 0, 0] = np.nan
    ref = jax.device_get(state.params)
    state, m = jitted(state, put_batch(bad, mesh), None)
    assert float(m["flow/skipped"]) == 1.0 and not np.isfinite(float(m["flow/loss"]))
    for a, b in zip(jax.tree.leaves(ref), jax.tree.leaves(state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state, m = jitted(state, put_batch(_batch("flow"), mesh), None)
    assert float(m["flow/skipped"]) == 0.0 and np.isfinite(float(m["flow/loss"]))


@pytest.mark.quick
def test_frozen_mask_names():
    _, params = nnx.split(StandIn(rngs=nnx.Rngs(0)))
    mask = frozen_mask(params, "flow")
    flat = {jax.tree_util.keystr(p): m for p, m in jax.tree_util.tree_leaves_with_path(mask)}
    assert all(m == ("disparity" in k) for k, m in flat.items())
    assert not any(jax.tree.leaves(frozen_mask(nnx.split(StandIn(rngs=nnx.Rngs(0), tasks=("flow",)))[1], "flow")))
