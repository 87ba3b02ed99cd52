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

    # float64, so that the only difference left (the order of the cross-device reductions) is ~1e-15
    cfg = get_config("tiny", num_blocks=1, multi_scale=False, tasks=("flow",), dtype="float64")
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
    json.dump(out, sys.stdout)
    """
)


def test_eight_devices_equal_one_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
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


def test_batch_divisibility_is_checked():
    from ematch_jax.train.sharding import local_batch_size, make_mesh

    mesh = make_mesh(1)
    assert local_batch_size(3, mesh) == 3
    with pytest.raises(ValueError, match="devices"):
        make_mesh(10_000)
