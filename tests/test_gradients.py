"""Autodiff everywhere: forward and reverse mode through the whole model with the default ``Ops()``; every custom
VJP of ``cpu_ops()`` against XLA's autodiff; the whole model's ``cpu_ops`` gradient against float64 XLA; the
losses and the ``align_corners`` resize; the same weights from one seed eagerly and under ``jax.jit``."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from jax.test_util import check_grads

from conftest import need_native_kernels
from ematch_jax.model import EMatch, get_config
from ematch_jax.model.ops import Ops

H, W = 32, 64


def _inputs(b=1, seed=0, dtype=np.float64):
    rng = np.random.default_rng(seed)
    v0 = rng.normal(size=(b, H, W, 15))
    v1 = np.roll(v0, 2, axis=2) + 0.1 * rng.normal(size=v0.shape)
    return jnp.asarray(v0.astype(dtype)), jnp.asarray(v1.astype(dtype))


def _split64(cfg, ops=Ops(), seed=0):
    graphdef, params = nnx.split(EMatch(cfg, ops=ops, rngs=nnx.Rngs(seed)))
    return graphdef, jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)


# the native kernels everywhere they apply at the tiny size (their default thresholds pick the paper model's layers)
def _all_kernels_options():
    from ematch_jax.kernels import CpuOptions

    return CpuOptions(winograd_min_pixels=0, winograd_min_channels=0, winograd_weight_grad_min_pixels=0,
                      winograd_weight_grad_min_channels=0)


def _stop_gradients(jaxpr, depth=0) -> list[int]:
    """The depths at which ``stop_gradient`` occurs in ``jaxpr`` and its sub-programs."""
    found = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "stop_gradient":
            found.append(depth)
        for value in eqn.params.values():
            sub = getattr(value, "jaxpr", value)
            if hasattr(sub, "eqns"):
                found += _stop_gradients(sub, depth + 1)
    return found


def _without_detach(fn, *args):
    """``fn`` (traced once at ``args``) with every top-level ``stop_gradient`` taken as the identity, and how
    many were opened. The release detaches the flow between refinements (RAFT's ``coords1.detach()``) and
    before warping by the coarser scale's flow, so finite differences see paths that autodiff drops on
    purpose; with those paths open every primitive's derivative rule is checked against them."""
    from jax.extend import core as jcore

    closed = jax.make_jaxpr(fn)(*args)
    depths = _stop_gradients(closed.jaxpr)
    assert depths and set(depths) == {0}, depths  # all where this interpreter opens them
    treedef = jax.tree.structure(args)
    out_tree = jax.tree.structure(jax.eval_shape(fn, *args))

    def opened(*a):
        env = {}
        read = lambda v: v.val if isinstance(v, jcore.Literal) else env[v]  # noqa: E731
        env.update(zip(closed.jaxpr.constvars, closed.consts))
        env.update(zip(closed.jaxpr.invars, jax.tree.leaves(a)))
        assert jax.tree.structure(a) == treedef
        for eqn in closed.jaxpr.eqns:
            ins = [read(v) for v in eqn.invars]
            if eqn.primitive.name == "stop_gradient":
                outs = ins
            else:
                params = eqn.primitive.get_bind_params(eqn.params)
                subfuns, params = params if isinstance(params, tuple) else ((), params)  # older jax: (subfuns, params)
                with eqn.ctx.manager:
                    outs = eqn.primitive.bind(*subfuns, *ins, **params)
                outs = outs if eqn.primitive.multiple_results else [outs]
            env.update(zip(eqn.outvars, outs))
        return jax.tree.unflatten(out_tree, [read(v) for v in closed.jaxpr.outvars])

    return opened, len(depths)


@pytest.mark.slow
def test_whole_model_check_grads_forward_and_reverse():
    """``check_grads`` in both modes on the tiny model, float64, ``Ops()``: both tasks (their heads and the shared
    trunk), every scale, train mode (every prediction), parameters and both inputs at once, against central
    differences with the release's detach points opened (:func:`_without_detach`)."""
    with jax.enable_x64(True):
        cfg = get_config("tiny", dtype="float64", precision="highest", num_blocks=1)  # one block: all its parts
        graphdef, params = _split64(cfg)
        # off the kinks: zero-initialised biases and LayerNorm offsets put ReLUs exactly at 0 on structurally
        # zero features (padding), where central differences average the two slopes
        jitter = np.random.default_rng(9)
        params = jax.tree.map(lambda a: a + 0.02 * jnp.asarray(jitter.normal(size=a.shape)), params)
        v0, v1 = _inputs()
        args = (params, v0, v1)

        def f(p, a, b):
            model = nnx.merge(graphdef, p)
            return model(a, b, task="flow", train=True), model(a, b, task="disparity", train=True)

        opened, n_stops = _without_detach(f, *args)
        assert n_stops >= 6
        check_grads(jax.jit(opened), args, order=1, modes=("fwd", "rev"), eps=1e-7, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_forward_mode_float32_default_ops():
    """``jax.jvp`` of the float32 tiny model on a CPU with the default ``Ops()`` (custom VJPs only come with
    ``cpu_ops``): the tangent equals the float64 model's to float32 rounding."""
    cfg = get_config("tiny", tasks=("flow",), multi_scale=False, precision="highest", num_blocks=1)
    model = EMatch(cfg, rngs=nnx.Rngs(0))
    v0, v1 = _inputs(dtype=np.float32)
    dv = jnp.asarray(np.random.default_rng(5).normal(size=v0.shape).astype(np.float32))
    out, tangent = jax.jit(lambda a, d: jax.jvp(lambda x: model(x, v1), (a,), (d,)))(v0, dv)
    with jax.enable_x64(True):
        graphdef, params = _split64(cfg.replace(dtype="float64"))
        f64 = lambda a: nnx.merge(graphdef, params)(a, v1.astype(jnp.float64))  # noqa: E731
        _, want = jax.jit(lambda a, d: jax.jvp(f64, (a,), (d,)))(v0.astype(jnp.float64), dv.astype(jnp.float64))
    assert tangent.dtype == jnp.float32 and np.isfinite(np.asarray(out)).all()
    want, tangent = np.asarray(want), np.asarray(tangent, np.float64)
    scale = float(np.abs(want).max())
    assert scale > 0 and float(np.abs(tangent - want).max()) <= 1e-3 * scale


def _op_cases(ops, rng):
    """``name -> (fn(*args), args)`` for every ``Ops`` field with a custom VJP in ``cpu_ops``, at sizes where its
    kernel runs."""
    f = lambda *s: rng.normal(size=s).astype(np.float32)  # noqa: E731
    dn = ("NHWC", "HWIO", "NHWC")

    def conv(strides, pads):
        return lambda x, w: ops.conv(x, w, strides, pads,
                                     dimension_numbers=jax.lax.conv_dimension_numbers(x.shape, w.shape, dn))

    from ematch_jax.model.layers import conv as conv_layer

    return {
        "conv_winograd": (conv((1, 1), ((1, 1), (1, 1))), (f(2, 8, 8, 16), f(3, 3, 16, 16) / 12)),
        "conv_native_weight_grad": (conv((2, 2), ((1, 1), (1, 1))), (f(2, 9, 9, 5), f(3, 3, 5, 7) / 7)),
        "conv_1x1_matmul_tn": (conv((1, 1), ((0, 0), (0, 0))), (f(2, 5, 6, 12), f(1, 1, 12, 9) / 3)),
        "conv_stem_padded": (conv((2, 2), ((3, 3), (3, 3))), (f(2, 12, 12, 3), f(7, 7, 3, 8) / 12)),
        "dense": (lambda x, w: ops.dot_general(x, w, (((3,), (0,)), ((), ()))), (f(2, 4, 5, 24), f(24, 16) / 5)),
        "attention": (ops.attention, (f(2, 20, 16), f(2, 30, 16), f(2, 30, 16))),
        "window_attention": (lambda q, k, v: ops.window_attention(q, k, v, splits=2, shift=True),
                             (f(2, 8, 8, 16), f(2, 8, 8, 16), f(2, 8, 8, 16))),
        "correlation": (lambda a, b, c: ops.correlation(a, b, c, radius=2),
                        (f(2, 6, 7, 16), f(2, 6, 7, 16), rng.uniform(-2, 8, size=(2, 6, 7, 2)).astype(np.float32))),
        "conv_shared_input": (
            lambda x, k1, k2: jnp.concatenate(ops.conv_shared_input(_two_convs(conv_layer, ops, k1, k2), x), axis=-1),
            (f(2, 6, 7, 12), f(3, 3, 12, 8) / 10, f(3, 3, 12, 5) / 10)),
    }


def _two_convs(conv_layer, ops, k1, k2):
    a = conv_layer(k1.shape[2], k1.shape[3], 3, ops=ops, dtype=k1.dtype, rngs=nnx.Rngs(0))
    b = conv_layer(k2.shape[2], k2.shape[3], 3, ops=ops, dtype=k2.dtype, rngs=nnx.Rngs(1))
    a.kernel = nnx.Param(k1)
    b.kernel = nnx.Param(k2)
    return a, b


@pytest.mark.slow
def test_every_cpu_ops_vjp_equals_xla_autodiff():
    """Each operation of ``cpu_ops()`` (its kernels in both passes) against ``Ops()`` (XLA in both passes,
    float64): values and the gradients of every operand, float32 tolerance."""
    need_native_kernels()
    from ematch_jax.kernels import cpu_ops

    cpu = cpu_ops(_all_kernels_options())
    cpu_cases = _op_cases(cpu, np.random.default_rng(1))
    with jax.enable_x64(True):
        ref_cases = _op_cases(Ops(), np.random.default_rng(1))
        for name, (fn, args) in cpu_cases.items():
            loss = lambda *a, fn=fn: jnp.sum(jnp.sin(fn(*a)))  # noqa: E731
            got = jax.jit(jax.value_and_grad(loss, argnums=tuple(range(len(args)))))(*args)
            ref_fn, ref_args = ref_cases[name]
            ref_args = tuple(jnp.asarray(a, jnp.float64) for a in ref_args)
            ref_loss = lambda *a, fn=ref_fn: jnp.sum(jnp.sin(fn(*a)))  # noqa: E731
            want = jax.jit(jax.value_and_grad(ref_loss, argnums=tuple(range(len(args)))))(*ref_args)
            for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
                assert g.dtype == jnp.float32, name
                scale = max(1.0, float(jnp.abs(w).max()))
                err = float(jnp.abs(g.astype(jnp.float64) - w).max())
                assert err <= 2e-5 * scale, (name, err, scale)


@pytest.mark.quick
def test_cpu_ops_kernels_are_in_the_program():
    """The comparison above is not vacuous: ``cpu_ops`` puts native calls into both passes of the operations."""
    need_native_kernels()
    from ematch_jax.kernels import cpu_ops

    cpu = cpu_ops(_all_kernels_options())
    for name, (fn, args) in _op_cases(cpu, np.random.default_rng(1)).items():
        loss = lambda *a, fn=fn: jnp.sum(jnp.sin(fn(*a)))  # noqa: E731
        fwd = jax.jit(loss).lower(*args).as_text()
        bwd = jax.jit(jax.grad(loss, argnums=tuple(range(len(args))))).lower(*args).as_text()
        if name in ("conv_stem_padded", "conv_shared_input"):  # XLA programs of another shape, no custom call
            continue
        assert "ematch_jax" in bwd, name
        if name not in ("dense", "conv_native_weight_grad", "conv_1x1_matmul_tn"):  # native backward, XLA forward
            assert "ematch_jax" in fwd, name


@pytest.mark.slow
def test_whole_model_cpu_ops_gradient_equals_float64_xla():
    """The flow loss's gradient through the float32 tiny model built with ``cpu_ops`` (every kernel it has: the
    disparity head's are the same operations, checked one by one above) against the same model's float64
    gradient through ``Ops()``."""
    need_native_kernels()
    from ematch_jax.kernels import cpu_ops
    from ematch_jax.train.losses import get_loss, split_loss_output

    cfg = get_config("tiny", precision="highest", tasks=("flow",), num_blocks=1)
    rng = np.random.default_rng(3)
    gts = {"flow": rng.normal(scale=2.0, size=(1, H, W, 2))}
    valid = jnp.asarray(rng.random((1, H, W)) > 0.2)

    def grads(graphdef, params, v0, v1, dtype):
        def loss(p):
            model = nnx.merge(graphdef, p)
            return sum(split_loss_output(get_loss(None, task)(model(v0, v1, task=task, train=True),
                                                              jnp.asarray(gt, dtype), valid))[0]
                       for task, gt in gts.items())

        return jax.jit(jax.value_and_grad(loss))(params)

    graphdef, params = nnx.split(EMatch(cfg, ops=cpu_ops(_all_kernels_options()), rngs=nnx.Rngs(0)))
    v0, v1 = _inputs(dtype=np.float32)
    l32, g32 = grads(graphdef, params, v0, v1, jnp.float32)
    with jax.enable_x64(True):
        graphdef64, params64 = _split64(cfg.replace(dtype="float64"))
        v0d, v1d = _inputs()
        l64, g64 = grads(graphdef64, params64, v0d, v1d, jnp.float64)
    assert abs(float(l32) - float(l64)) <= 1e-4 * abs(float(l64))
    g32, g64 = (jax.tree.map(lambda a: np.asarray(a, np.float64), g) for g in (g32, g64))
    scale = max(float(np.abs(a).max()) for a in jax.tree.leaves(g64))
    err = max(float(np.abs(a - b).max()) for a, b in zip(jax.tree.leaves(g32), jax.tree.leaves(g64)))
    # the model's own float32 rounding (XLA's float32 gradient is as far from float64; a wrong VJP is O(scale))
    assert scale > 0 and err <= 2e-3 * scale, (err, scale)


@pytest.mark.parametrize("name", ["l1", "smooth_l1", "l2"])
def test_losses_check_grads(name):
    """Sequence losses in both modes, float64, with a mask, away from the kinks of |x| and the max-value cut."""
    from ematch_jax.train import losses

    fn = {"l1": losses.l1_sequence_loss, "smooth_l1": losses.smooth_l1_sequence_loss,
          "l2": losses.l2_sequence_loss}[name]
    with jax.enable_x64(True):
        rng = np.random.default_rng(4)
        preds = jnp.asarray(rng.normal(size=(3, 2, 5, 6, 2)))
        gt = jnp.asarray(rng.normal(size=(2, 5, 6, 2)) + 0.5)
        valid = jnp.asarray(rng.random((2, 5, 6)) > 0.3)

        def f(p, g):
            out = fn(p, g, valid)
            return out[0] if isinstance(out, tuple) else out

        check_grads(f, (preds, gt), order=1, modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize("align_corners", [True, False])
def test_resize_check_grads(align_corners):
    from ematch_jax.model.upsample import resize_bilinear

    with jax.enable_x64(True):
        x = jnp.asarray(np.random.default_rng(6).normal(size=(2, 4, 6, 3)))
        for size in ((8, 12), (3, 5)):
            check_grads(jax.jit(lambda a, s=size: resize_bilinear(a, s, align_corners=align_corners)), (x,), order=1,
                        modes=("fwd", "rev"), eps=1e-6)


@pytest.mark.parametrize("ops_name", ["xla", "cpu"])
def test_same_seed_same_weights_eager_and_jit(ops_name):
    """The initialisers draw the same numbers whether the model is built eagerly or under ``jax.jit`` (and with
    either ``Ops``: the weights do not depend on the kernels)."""
    ops = Ops()
    if ops_name == "cpu":
        need_native_kernels()
        from ematch_jax.kernels import cpu_ops

        ops = cpu_ops()
    cfg = get_config("tiny")
    eager = nnx.state(EMatch(cfg, ops=ops, rngs=nnx.Rngs(7)), nnx.Param)
    traced = jax.jit(lambda: nnx.state(EMatch(cfg, ops=ops, rngs=nnx.Rngs(7)), nnx.Param))()
    plain = nnx.state(EMatch(cfg, rngs=nnx.Rngs(7)), nnx.Param)
    leaves = jax.tree.leaves_with_path(eager)
    assert len(leaves) == len(jax.tree.leaves(traced)) > 50
    for (path, a), b, c in zip(leaves, jax.tree.leaves(traced), jax.tree.leaves(plain)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c), err_msg=jax.tree_util.keystr(path))
    other = jax.tree.leaves(nnx.state(EMatch(cfg, rngs=nnx.Rngs(8)), nnx.Param))
    assert any(not np.array_equal(a, b) for (_, a), b in zip(leaves, other))


@pytest.mark.quick
def test_ops_fields_all_have_a_gradient_case():
    """Every replaceable operation in ``Ops`` is exercised above (a new field needs its case here)."""
    fields = {f.name for f in dataclasses.fields(Ops)} - {"name", "sin_cos"}
    covered = {"conv", "dot_general", "attention", "window_attention", "correlation", "conv_shared_input"}
    assert fields == covered, fields ^ covered
