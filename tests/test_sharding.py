"""Data parallelism: train steps on 8 (fake CPU) devices equal the steps on 1 device, same global batch."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from conftest import suite_xla_flags

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import jax, numpy as np
    from jax.sharding import PartitionSpec as P
    assert len(jax.devices()) == 8, jax.devices()
    from ematch_jax.model import get_config
    from ematch_jax.train.optim import make_optimizer, onecycle_schedule
    from ematch_jax.train.sharding import make_mesh, put_batch, tree_shardings
    from ematch_jax.train.state import TrainState
    from ematch_jax.train.step import jit_train_step, make_train_step
    from ematch_jax.train.trainer import init_model

    # float64, so that the only difference left (the order of the cross-device reductions) is ~1e-15; one scale and
    # no ConvGRU in the encoder, to compile in seconds (the data parallelism does not depend on the architecture)
    cfg = get_config("tiny", num_blocks=1, multi_scale=False, use_convgru=False, tasks=("flow",), dtype="float64")
    graphdef, params = init_model(cfg, 0)
    params = jax.tree.map(lambda x: np.asarray(x, np.float64), jax.device_get(params))  # host copy per mesh
    sched = onecycle_schedule(100, 4e-4, pct_start=0.05)
    tx = make_optimizer(sched)
    step = make_train_step(graphdef, tx, updates=("flow",), schedule=sched)
    rng = np.random.default_rng(0)
    batch = {"v0": rng.normal(size=(8, 32, 64, 15)),
             "v1": rng.normal(size=(8, 32, 64, 15)),
             "valid": rng.random((8, 32, 64)) > 0.3,
             "flow": rng.normal(scale=3.0, size=(8, 32, 64, 2))}
    out = {}
    for n in (1, 8):
        mesh = make_mesh(n)
        state = TrainState.create(params, tx, seed=0)
        jitted, sh = jit_train_step(step, mesh, state)
        state = jax.device_put(state, sh)
        b = put_batch(batch, mesh)
        assert b["v0"].sharding.spec == P("data") and len(b["v0"].addressable_shards) == n
        for _ in range(2):
            state, m = jitted(state, b, None)
        leaf = jax.tree.leaves(state.params)[0]
        assert leaf.sharding.is_fully_replicated and len(leaf.devices()) == n
        flat = {jax.tree_util.keystr(p): np.asarray(x).tolist() for p, x in jax.tree_util.tree_leaves_with_path(state.params)}
        out[n] = {"metrics": {k: float(v) for k, v in m.items()}, "params": flat}
    # the FSDP rule is the same step with sharded parameters
    mesh = make_mesh(8)
    sh = tree_shardings(mesh, {"big": np.zeros((512, 256), np.float32), "small": np.zeros((3, 8), np.float32)}, "fsdp")
    out["fsdp_specs"] = {k: list(v.spec) for k, v in sh.items()}

    # ... on the model: one train step under the 'fsdp' rule equals the replicated step on the same 8 devices.
    # A matching-only tiny model (compiles in seconds) whose upsampler kernel (1, 1, 128, 576) is over the
    # rule's size threshold: it and its Adam moments are split over the devices, the rest is replicated.
    fcfg = get_config("tiny", multi_scale=False, tasks=("flow",), dtype="float64", use_trn=False, groups=1,
                      use_sca=False, use_refinement=False, upsampler_channels=128)
    fgraph, fparams = init_model(fcfg, 0)
    fparams = jax.tree.map(lambda x: np.asarray(x, np.float64), jax.device_get(fparams))
    fstep = make_train_step(fgraph, tx, updates=("flow",), schedule=sched)
    fbatch = {k: v[:, :, :32] for k, v in batch.items()}
    start = jax.tree_util.tree_leaves_with_path(TrainState.create(fparams, tx, seed=0))
    start = {jax.tree_util.keystr(p): np.asarray(x, np.float64) for p, x in start}
    runs = {}
    for rule in ("replicated", "fsdp"):
        state = TrainState.create(fparams, tx, seed=0)
        jitted, sh = jit_train_step(fstep, mesh, state, rule=rule)
        state = jax.device_put(state, sh)
        b = put_batch(fbatch, mesh)
        # XLA:CPU's backend optimisations would take most of the time (the SPMD partitioning is done before)
        state, m = jitted.lower(state, b, None).compile({"xla_backend_optimization_level": 0})(state, b, None)
        leaves = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(state)}
        runs[rule] = {"metrics": {k: float(v) for k, v in m.items()}, "leaves": leaves}
    out["fsdp_step"] = {"metrics": {r: v["metrics"] for r, v in runs.items()}, "leaves": {}}
    for k, x0 in start.items():
        rep, fs = runs["replicated"]["leaves"][k], runs["fsdp"]["leaves"][k]
        # the step's change (params: the update; Adam moments: the clipped gradient and its square)
        d_rep, d_fs = np.asarray(rep, np.float64) - x0, np.asarray(fs, np.float64) - x0
        out["fsdp_step"]["leaves"][k] = {
            "diff": float(np.max(np.abs(d_fs - d_rep), initial=0.0)), "scale": float(np.max(np.abs(d_rep), initial=0.0)),
            "spec": [a for a in fs.sharding.spec], "replicated": bool(fs.sharding.is_fully_replicated),
            "shard_shape": list(fs.addressable_shards[0].data.shape), "shape": list(fs.shape),
            "replicated_run_replicated": bool(rep.sharding.is_fully_replicated)}
    json.dump(out, sys.stdout)
    """
)


@pytest.mark.slow
def test_eight_devices_equal_one_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = suite_xla_flags("--xla_force_host_platform_device_count=8")
    env["JAX_PLATFORMS"] = "cpu"
    env["JAX_ENABLE_X64"] = "1"
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    out = json.loads(res.stdout)
    one, eight = out["1"], out["8"]
    for k, v in one["metrics"].items():
        assert eight["metrics"][k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    assert one["params"].keys() == eight["params"].keys()
    for k in one["params"]:
        np.testing.assert_allclose(np.asarray(eight["params"][k]), np.asarray(one["params"][k]), rtol=1e-9, atol=1e-12, err_msg=k)
    assert out["fsdp_specs"] == {"big": ["data", None], "small": []}  # FSDP: large leaves split, small replicated

    _assert_fsdp_step_equals_replicated(out["fsdp_step"])


def _assert_fsdp_step_equals_replicated(f):
    """One FSDP train step of a model == the replicated step (``SCRIPT``'s ``fsdp_step``): the loss and
    metrics, the parameters' update and Adam's moments (i.e. the gradients). Float64, so only the order of
    the cross-device sums differs."""
    rep_metrics, fsdp_metrics = f["metrics"]["replicated"], f["metrics"]["fsdp"]
    assert rep_metrics["flow/skipped"] == 0.0 and rep_metrics["flow/loss"] > 0.0
    for k, v in rep_metrics.items():
        assert fsdp_metrics[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    leaves = f["leaves"]
    grad_scale = {k.split(".mu", 1)[1]: leaf["scale"] for k, leaf in leaves.items() if ".mu[" in k}
    for k, leaf in leaves.items():
        # float64 rounding: measured <= 1e-15 relative (moments) and 2e-12 relative (parameters' updates),
        # except where a gradient is 0 up to rounding (the encoder's downsample biases, ~1e-19): Adam divides
        # it by eps (1e-8), so that update is lr * g / eps, rounding noise too (measured 2.7e-14, lr 1.6e-5)
        zero_grad = k.startswith(".params") and grad_scale[k[len(".params"):]] < 1e-12 * max(grad_scale.values())
        atol = rep_metrics["lr"] * 1e-6 if zero_grad else 1e-15
        assert leaf["diff"] <= 1e-9 * leaf["scale"] + atol, (k, leaf)
    # not vacuous: the FSDP state is really split (the upsampler kernel and its two Adam moments, on the
    # 576-wide axis), everything in the replicated run is replicated, and the step changed what it compared
    sharded = {k: leaf for k, leaf in leaves.items() if not leaf["replicated"]}
    assert len(sharded) == 3 and all("upsampler" in k and "conv2" in k and "kernel" in k for k in sharded), sorted(sharded)
    assert sum(".mu" in k for k in sharded) == 1 and sum(".nu" in k for k in sharded) == 1, sorted(sharded)
    for leaf in sharded.values():
        assert leaf["shape"] == [1, 1, 128, 576] and leaf["spec"] == [None, None, None, "data"], leaf
        assert leaf["shard_shape"] == [1, 1, 128, 72] and leaf["scale"] > 0.0, leaf
    assert all(leaf["replicated_run_replicated"] for leaf in leaves.values())
    assert sum(leaf["scale"] > 0.0 for k, leaf in leaves.items() if k.startswith(".params")) > 10


@pytest.mark.quick
def test_batch_divisibility_is_checked():
    from ematch_jax.train.sharding import local_batch_size, make_mesh

    mesh = make_mesh(1)
    assert local_batch_size(3, mesh) == 3
    with pytest.raises(ValueError, match="devices"):
        make_mesh(10_000)
