"""The native CPU kernels (``cpu_ops()``) under data parallelism: a float32 train step on 8 fake CPU devices equals the
step on 1 device, and each kernel runs on its device's own samples (``ematch_jax/kernels/batch_shards.py``)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from conftest import need_native_kernels

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import json, re, sys
    import jax, jax.numpy as jnp, numpy as np, optax
    from flax import nnx
    from jax.sharding import NamedSharding, PartitionSpec as P
    assert len(jax.devices()) == 8, jax.devices()
    from ematch_jax.kernels import CpuOptions, cpu_ops
    from ematch_jax.model import EMatch, get_config
    from ematch_jax.train.sharding import make_mesh, put_batch
    from ematch_jax.train.state import TrainState
    from ematch_jax.train.step import jit_train_step, make_train_step

    # every 3x3 convolution by Winograd (the tiny model's are below the default thresholds)
    options = CpuOptions(winograd_min_pixels=0, winograd_min_channels=0, winograd_weight_grad_min_pixels=0,
                         winograd_weight_grad_min_channels=0)
    ops = cpu_ops(options)
    out = {"steps": {}, "ops": {}}
    mesh1, mesh8 = make_mesh(1), make_mesh(8)

    def max_abs(a, b):
        return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
                   for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))

    def scale(a):
        return max(float(np.max(np.abs(np.asarray(x)))) for x in jax.tree.leaves(a))

    def dense_rows(text):
        return sorted({int(r) for r in re.findall(
            r"f32\\[(\\d+),\\d+\\]\\S* custom-call\\([^)]*\\), custom_call_target=\\"ematch_jax_dense", text)})

    # ---- one train step of the tiny model (one scale, no ConvGRU in the encoder, to compile in seconds: the
    # windows are checked below), SGD so that the parameters' change is the gradient itself
    cfg = get_config("tiny", num_blocks=1, multi_scale=False, use_convgru=False, tasks=("flow",))
    graphdef, params = nnx.split(EMatch(cfg, ops=ops, rngs=nnx.Rngs(0)))
    params = jax.tree.map(np.asarray, jax.device_get(params))
    tx = optax.sgd(1.0)
    step = make_train_step(graphdef, tx, updates=("flow",))
    rng = np.random.default_rng(0)
    batch = {"v0": rng.normal(size=(8, 32, 64, 15)).astype(np.float32),
             "v1": rng.normal(size=(8, 32, 64, 15)).astype(np.float32),
             "valid": rng.random((8, 32, 64)) > 0.3,
             "flow": rng.normal(scale=3.0, size=(8, 32, 64, 2)).astype(np.float32)}
    results = {}
    for n, mesh in ((1, mesh1), (8, mesh8)):
        # (jit_train_step shows the kernels the mesh while the step is traced, as the trainer uses it)
        state = TrainState.create(params, tx, seed=0)
        jitted, sh = jit_train_step(step, mesh, state)
        state = jax.device_put(state, sh)
        b = put_batch(batch, mesh)
        compiled = jitted.lower(state, b, None).compile()
        state, m = compiled(state, b, None)
        text = compiled.as_text()
        update = jax.tree.map(lambda new, old: np.asarray(new) - old, state.params, params)
        results[n] = update
        out["steps"][n] = {"metrics": {k: float(v) for k, v in m.items()}, "all_gathers": text.count("all-gather("),
                           "dense_rows": dense_rows(text)}
    out["update_diff"] = max_abs(results[8], results[1])
    out["update_scale"] = scale(results[1])

    # ---- each kernel's operation, values and gradients: 8 devices with the mesh set (per-shard kernels),
    # 8 devices without it (XLA gathers the batch), against 1 device
    rng = np.random.default_rng(1)
    f = lambda *s: rng.normal(size=s).astype(np.float32)
    dn = ("NHWC", "HWIO", "NHWC")
    conv = lambda s, p: (lambda x, w: ops.conv(x, w, s, p, dimension_numbers=jax.lax.conv_dimension_numbers(
        x.shape, w.shape, dn)))
    cases = {
        "winograd": (conv((1, 1), ((1, 1), (1, 1))), (f(8, 8, 8, 16), f(3, 3, 16, 16) / 12), (True, False)),
        "conv_weight_grad": (conv((2, 2), ((1, 1), (1, 1))), (f(8, 9, 9, 5), f(3, 3, 5, 7) / 7), (True, False)),
        "matmul_tn_1x1": (conv((1, 1), ((0, 0), (0, 0))), (f(8, 5, 6, 12), f(1, 1, 12, 9) / 3), (True, False)),
        "dense": (lambda x, w: ops.dot_general(x, w, (((3,), (0,)), ((), ()))), (f(8, 4, 5, 24), f(24, 16) / 5),
                  (True, False)),
        "attention": (ops.attention, (f(8, 20, 16), f(8, 30, 16), f(8, 30, 16)), (True, True, True)),
        "window_attention": (lambda q, k, v: ops.window_attention(q, k, v, splits=2, shift=True),
                             (f(8, 8, 8, 16), f(8, 8, 8, 16), f(8, 8, 8, 16)), (True, True, True)),
        "correlation": (lambda a, b, c: ops.correlation(a, b, c, radius=2),
                        (f(8, 6, 7, 16), f(8, 6, 7, 16), rng.uniform(-2, 8, size=(8, 6, 7, 2)).astype(np.float32)),
                        (True, True, True)),
    }
    for name, (fn, args, batched) in cases.items():
        loss = lambda *a, fn=fn: jnp.sum(jnp.sin(fn(*a)))
        run = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(args)))))
        ref = run(*args)
        put = lambda a, b: jax.device_put(a, NamedSharding(mesh8, P("data") if b else P()))
        sharded = [put(a, b) for a, b in zip(args, batched)]
        with jax.set_mesh(mesh8):
            run8 = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(args)))))
            text = run8.lower(*sharded).compile().as_text()
            with_mesh = run8(*sharded)
        without_mesh = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(args)))))(*sharded)
        out["ops"][name] = {"with_mesh": max_abs(with_mesh, ref), "without_mesh": max_abs(without_mesh, ref),
                            "scale": scale(ref), "all_gathers": text.count("all-gather(")}
    json.dump(out, sys.stdout)
    """
)


@pytest.mark.quick
def test_batch_axes_split_only_over_meshes_that_divide_the_batch():
    """Where :func:`per_batch_shard` splits a batch: no mesh, or a mesh of one device, calls the kernel directly
    (the one-device program unchanged); a function of the batch is then the plain call's."""
    import jax
    import numpy as np
    from ematch_jax.kernels.batch_shards import batch_axes, per_batch_shard
    from ematch_jax.train.sharding import make_mesh

    assert batch_axes(8) == ()
    with jax.set_mesh(make_mesh(1)):
        assert batch_axes(8) == ()
        x = np.arange(24, dtype=np.float32).reshape(4, 6)
        out = jax.jit(lambda a, w: per_batch_shard(lambda a, w: a * w, a, w, batched=(True, False)))(x, x[0])
    np.testing.assert_array_equal(np.asarray(out), x * x[0])


@pytest.mark.slow
def test_kernels_on_eight_devices_equal_one_device():
    need_native_kernels()
    env = dict(os.environ)
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=8"
    env["JAX_PLATFORMS"] = "cpu"
    env.pop("JAX_ENABLE_X64", None)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-4000:]
    out = json.loads(res.stdout)
    one, eight = out["steps"]["1"], out["steps"]["8"]
    for k, v in one["metrics"].items():
        assert eight["metrics"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert one["metrics"]["flow/skipped"] == 0.0
    # float32 sums in another order (per-device partial sums, then the all-reduce)
    assert out["update_diff"] <= 1e-5 * out["update_scale"], (out["update_diff"], out["update_scale"])
    # each device's kernels saw its own samples: no batch gathered, the dense kernels on an eighth of the rows
    assert eight["all_gathers"] == 0
    assert eight["dense_rows"] == [r // 8 for r in one["dense_rows"]] and one["dense_rows"]
    for name, r in out["ops"].items():
        for mode in ("with_mesh", "without_mesh"):
            assert r[mode] <= 2e-5 * max(1.0, r["scale"]), (name, mode, r)
        assert r["all_gathers"] == 0, (name, r)
