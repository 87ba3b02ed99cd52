"""EMatch model (tiny config): config, shapes and dtypes, modes, ablations, gradients, retracing."""
from __future__ import annotations

import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from ematch_jax.model import EMatch, EMatchConfig, forward, get_config

H, W = 32, 64


def _inputs(b=1, h=H, w=W, bins=15, seed=0):
    rng = np.random.default_rng(seed)
    v0 = rng.normal(size=(b, h, w, bins)).astype(np.float32)
    v1 = np.roll(v0, 2, axis=2) + 0.1 * rng.normal(size=v0.shape).astype(np.float32)
    return jnp.asarray(v0), jnp.asarray(v1)


def _jit_forward(model, task, train):
    graphdef, params = nnx.split(model)
    fn = jax.jit(lambda p, a, b: forward(graphdef, p, a, b, task=task, train=train))
    return fn, params


# ------------------------------------------------------------------ config
def test_config_roundtrip_and_presets():
    cfg = get_config("paper", tasks=("flow",), compat="official")
    d = json.loads(json.dumps(cfg.to_dict()))
    assert EMatchConfig.from_dict(d) == cfg
    assert d["matchers"] == {"flow": ["global_2d", "local_2d"], "disparity": ["global_1d", "local_1d"]}
    assert cfg.num_predictions == 8 and cfg.stride == 32
    assert get_config("tiny", matchers={"flow": ("global_2d", "local_2d")}, tasks=("flow",)).matcher_names("flow")[1] == "local_2d"
    assert hash(get_config("tiny")) == hash(get_config("tiny"))
    assert get_config("paper", multi_scale=False).final_factor == 8


@pytest.mark.parametrize("overrides,match", [
    (dict(tasks=("optical",)), "tasks"),
    (dict(bins=16), "divisible by groups"),
    (dict(compat="torch"), "compat"),
    (dict(dtype="int8"), "dtype"),
    (dict(matchers={"flow": ("global_2d", "nope"), "disparity": ("global_1d", "local_1d")}), "unknown matcher"),
    (dict(num_heads=2), "num_heads"),
    (dict(precision="fast"), "precision"),
])
def test_config_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        get_config("tiny", **overrides)
    with pytest.raises(ValueError, match="unknown EMatchConfig fields"):
        EMatchConfig.from_dict({"colour": 1})
    with pytest.raises(ValueError, match="preset"):
        get_config("huge")


def test_input_checks():
    model = EMatch(get_config("tiny", tasks=("flow",)), rngs=nnx.Rngs(0))
    v0, v1 = _inputs(h=40)
    with pytest.raises(ValueError, match="multiples of 32"):
        model(v0, v1)
    v0, v1 = _inputs()
    with pytest.raises(ValueError, match="task 'disparity' not in"):
        model(v0, v1, task="disparity")
    with pytest.raises(ValueError, match="bins=15"):
        model(v0[..., :5], v1[..., :5])


# ------------------------------------------------------------- shapes/modes
@pytest.mark.parametrize("compat,task", [("official", "flow"), ("corrected", "disparity")])
def test_shapes_train_and_eval(compat, task):
    cfg = get_config("tiny", compat=compat)
    model = EMatch(cfg, rngs=nnx.Rngs(0))
    v0, v1 = _inputs(b=2)
    n = cfg.num_predictions
    assert n == 4
    train_fn, params = _jit_forward(model, task, True)
    preds = train_fn(params, v0, v1)
    tail = (2,) if task == "flow" else ()
    chex.assert_shape(preds, (n, 2, H, W) + tail)
    chex.assert_type(preds, jnp.float32)
    chex.assert_tree_all_finite(preds)
    if task == "disparity":
        assert float(preds.min()) >= 0.0  # clamped after every update; upsampling keeps it >= 0
    eval_fn, _ = _jit_forward(model, task, False)
    out = eval_fn(params, v0, v1)
    chex.assert_shape(out, (2, H, W) + tail)
    # eval returns the last training prediction
    np.testing.assert_allclose(np.asarray(out), np.asarray(preds[-1]), rtol=1e-5, atol=1e-5)


def test_official_and_corrected_differ_only_where_documented():
    """Same weights: the disparity match is identical in both modes, its refinement (lookup at
    ``(x + d, y + d)`` vs ``(x - d, y)``) is not."""
    v0, v1 = _inputs()
    outs = {}
    for compat in ("official", "corrected"):
        model = EMatch(get_config("tiny", compat=compat, multi_scale=False), rngs=nnx.Rngs(3))
        fn, params = _jit_forward(model, "disparity", True)
        outs[compat] = np.asarray(fn(params, v0, v1))
    do, dc = outs["official"], outs["corrected"]
    np.testing.assert_allclose(do[0], dc[0], rtol=1e-6, atol=1e-6)
    assert np.abs(do[1] - dc[1]).max() > 1e-6


@pytest.mark.parametrize("compat", ["official", "corrected"])
def test_dead_disparity_head_gets_a_gradient_only_when_corrected(compat):
    """A refinement head whose update drives every disparity below 0 predicts 0 in both modes; the
    release's clamp then passes no gradient to it (it can never recover), the corrected one does."""
    model = EMatch(get_config("tiny", compat=compat, multi_scale=False, use_sca=False, tasks=("disparity",)),
                   rngs=nnx.Rngs(0))
    model.refine_disparity.flow_head.conv2.bias[...] = jnp.full((1,), -1e3)
    graphdef, params = nnx.split(model)
    v0, v1 = _inputs()

    def loss(p):
        preds = forward(graphdef, p, v0, v1, task="disparity", train=True)
        return jnp.mean(jnp.abs(preds[-1] - 3.0)), preds

    (value, preds), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(params)
    assert float(jnp.abs(preds[-1]).max()) == 0.0 and float(preds[0].min()) >= 0.0  # same values in both modes
    g = float(grads["refine_disparity"]["flow_head"]["conv2"]["bias"][...][0])
    if compat == "official":
        assert g == 0.0
    else:
        assert g < 0.0  # descent raises the bias: the head comes back


@pytest.mark.parametrize("switch", ["use_trn", "use_convgru", "use_sca", "use_self_attn", "use_cross_attn",
                                    "use_ffn", "use_position", "multi_scale", "use_refinement"])
def test_ablation_switches_build_and_run(switch):
    cfg = get_config("tiny", **{switch: False})
    model = EMatch(cfg, rngs=nnx.Rngs(0))
    task = "disparity" if switch in ("use_convgru", "use_self_attn", "use_position") else "flow"
    fn, params = _jit_forward(model, task, True)
    out = fn(params, *_inputs())
    expected = (cfg.num_predictions, 1, H, W) + ((2,) if task == "flow" else ())
    chex.assert_shape(out, expected)
    chex.assert_tree_all_finite(out)
    full = nnx.state(EMatch(get_config("tiny"), rngs=nnx.Rngs(0)), nnx.Param)
    n_full = sum(x.size for x in jax.tree.leaves(full))
    n = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    if switch not in ("use_position", "use_cross_attn"):
        assert n != n_full  # the switch removes (or resizes) modules
    if switch == "multi_scale":
        assert cfg.num_predictions == 2 and model.upsampler.conv2.kernel[...].shape[-1] == 8 * 8 * 9
    if switch == "use_refinement":
        assert cfg.num_predictions == 2


def test_bfloat16_compute_float32_params():
    model = EMatch(get_config("tiny", dtype="bfloat16", tasks=("flow",), precision="default"), rngs=nnx.Rngs(0))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    fn, params = _jit_forward(model, "flow", False)
    out = fn(params, *_inputs())
    chex.assert_shape(out, (1, H, W, 2))
    chex.assert_type(out, jnp.float32)
    chex.assert_tree_all_finite(out)


def test_jit_does_not_retrace_and_grads_flow():
    model = EMatch(get_config("tiny", tasks=("flow",), remat=True, multi_scale=False), rngs=nnx.Rngs(0))
    graphdef, params = nnx.split(model)
    traces = []

    def loss(p, a, b):
        traces.append(1)
        return jnp.mean(jnp.abs(forward(graphdef, p, a, b, task="flow", train=True)))

    step = jax.jit(jax.value_and_grad(loss))
    for seed in range(3):
        value, grads = step(params, *_inputs(seed=seed))
    assert len(traces) == 1
    assert np.isfinite(float(value))
    g = jax.tree.leaves(grads)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in g)
    # gradients reach the encoder, the attention and the refinement head
    assert float(jnp.abs(grads["backbone"]["conv1"]["kernel"][...]).max()) > 0
    assert float(jnp.abs(grads["transformer"]["layers"][0]["self_attn"]["q_proj"]["kernel"][...]).max()) > 0
    assert float(jnp.abs(grads["refine_flow"]["flow_head"]["conv2"]["kernel"][...]).max()) > 0


# --------------------------------------------------------------- gradients
def test_check_grads_attention_and_convgru():
    from jax.test_util import check_grads

    from ematch_jax.model.attention import TransformerLayer, shift_window_mask
    from ematch_jax.model.layers import ConvGRU

    with jax.enable_x64(True):
        layer = TransformerLayer(8, ffn=True, ffn_expansion=2, dtype=jnp.float64, rngs=nnx.Rngs(0))
        gdef, st = nnx.split(layer)
        st = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), st)
        rng = np.random.default_rng(0)
        s = jnp.asarray(rng.normal(size=(1, 4, 6, 8)))
        t = jnp.asarray(rng.normal(size=(1, 4, 6, 8)))
        for splits, shift in [(1, False), (2, True)]:
            f = lambda p, a, b: nnx.merge(gdef, p)(a, b, splits=splits, shift=shift)
            check_grads(f, (st, s, t), order=1, modes=["rev"], atol=1e-4, rtol=1e-4, eps=1e-6)
        gru = ConvGRU(3, 2, dtype=jnp.float64, rngs=nnx.Rngs(1))
        gdef2, st2 = nnx.split(gru)
        st2 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), st2)
        h = jnp.asarray(rng.normal(size=(1, 4, 4, 3)))
        x = jnp.asarray(rng.normal(size=(1, 4, 4, 2)))
        check_grads(lambda p, a, b: nnx.merge(gdef2, p)(a, b), (st2, h, x), order=1, modes=["rev"],
                    atol=1e-4, rtol=1e-4, eps=1e-6)
    m = shift_window_mask(4, 6, 2)
    assert m.shape == (4, 6, 6) and set(np.unique(m)) == {0.0, -100.0}
    assert np.all(m[0] == 0)  # the top-left window is one region


def test_window_attention_is_local_and_shift_moves_it():
    from ematch_jax.model.attention import attend

    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.normal(size=(1, 8, 8, 4)).astype(np.float32)) for _ in range(3))
    base = attend(q, k, v, splits=2, shift=False)
    v2 = v.at[0, 7, 7].add(10.0)  # bottom-right window only
    out = attend(q, k, v2, splits=2, shift=False)
    changed = np.abs(np.asarray(out - base)).max(axis=-1)[0] > 1e-6
    assert changed[4:, 4:].all() and not changed[:4].any() and not changed[:, :4].any()
    full = attend(q, k, v2, splits=1, shift=False)
    assert (np.abs(np.asarray(full - attend(q, k, v, splits=1, shift=False))).max(axis=-1) > 1e-6).all()


@pytest.mark.parametrize("n_q,rows", [(24, 8), (23, 5)])
def test_full_attention_query_chunks(n_q, rows):
    """Global attention computed in query chunks (CPU default) gives the one-pass values, also when
    the rows do not divide the queries (padded chunk), and its gradients (float64)."""
    from jax.test_util import check_grads

    from ematch_jax.model.attention import full_attention

    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        q = jnp.asarray(rng.normal(size=(2, n_q, 4)))
        k, v = (jnp.asarray(rng.normal(size=(2, 17, 4))) for _ in range(2))
        ref = full_attention(q, k, v, chunk_rows=None)
        out = full_attention(q, k, v, chunk_rows=rows)
        chex.assert_shape(out, (2, n_q, 4))
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-14)
        check_grads(lambda a, b, c: full_attention(a, b, c, chunk_rows=rows), (q, k, v), order=1,
                    modes=("rev",), eps=1e-6)
    q32, k32, v32 = (jnp.asarray(x, jnp.float32) for x in (q, k, v))
    # float32: equal but for the order XLA's matrix product sums in for another row count (bitwise on
    # AVX-512 machines, within a few ulps on AVX2 ones)
    np.testing.assert_allclose(full_attention(q32, k32, v32, chunk_rows=rows),
                               full_attention(q32, k32, v32, chunk_rows=None), rtol=0, atol=1e-6)


def test_conv_shared_input_equals_separate_convs():
    """The ConvGRU runs its z and r convs as one wider convolution: the same values and gradients
    as the two layers, and a clear error for layers of different geometry."""
    from jax.test_util import check_grads

    from ematch_jax.model.layers import conv, conv_shared_input

    with jax.enable_x64(True):
        a = conv(6, 3, 3, dtype=jnp.float64, rngs=nnx.Rngs(0))
        b = conv(6, 5, 3, dtype=jnp.float64, rngs=nnx.Rngs(1))
        b.bias[...] = jnp.linspace(-1.0, 1.0, 5, dtype=jnp.float32)
        x = jnp.asarray(np.random.default_rng(3).normal(size=(2, 7, 9, 6)))
        ya, yb = conv_shared_input((a, b), x)
        chex.assert_shape((ya, yb), [(2, 7, 9, 3), (2, 7, 9, 5)])
        np.testing.assert_allclose(ya, a(x), atol=1e-12)
        np.testing.assert_allclose(yb, b(x), atol=1e-12)
        graphdef, state = nnx.split((a, b))
        state = jax.tree.map(lambda t: jnp.asarray(t, jnp.float64), state)
        check_grads(lambda x, s: sum(jnp.sum(jnp.sin(y)) for y in conv_shared_input(nnx.merge(graphdef, s), x)),
                    (x, state), order=1, modes=("rev",))
    with pytest.raises(ValueError, match="same geometry"):
        conv_shared_input((conv(6, 3, 3, rngs=nnx.Rngs(0)), conv(6, 3, 1, rngs=nnx.Rngs(0))), x)


@pytest.mark.parametrize("ci,stride,bias", [(3, 2, False), (15, 1, True)])
def test_conv_padded_inputs_equals_conv(ci, stride, bias):
    """The TRN stem pads its 3 (or 15) input channels to 4 (16) for XLA:CPU's fast kernels: same values
    and gradients as the plain convolution."""
    from jax.test_util import check_grads

    from ematch_jax.model.layers import conv, conv_padded_inputs

    with jax.enable_x64(True):
        layer = conv(ci, 5, 7, stride=stride, padding=3, bias=bias, dtype=jnp.float64, rngs=nnx.Rngs(0))
        if bias:
            layer.bias[...] = jnp.linspace(-1.0, 1.0, 5, dtype=jnp.float32)
        x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 9, 11, ci)))
        out = conv_padded_inputs(layer, x)
        chex.assert_shape(out, layer(x).shape)
        np.testing.assert_allclose(out, layer(x), atol=1e-12)

        graphdef, state = nnx.split(layer)
        state = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), state)   # params are kept float32
        check_grads(lambda x, s: conv_padded_inputs(nnx.merge(graphdef, s), x), (x, state), order=1,
                    modes=("rev",))


@pytest.mark.parametrize("n,ci,co,k", [(2, 96, 48, 3), (1, 64, 64, 5), (1, 16, 2, 3)])
def test_conv_gemm_weight_grad(n, ci, co, k):
    """'same' convolutions with many channels take their CPU weight gradient from per-tap GEMMs where the
    native kernel does not apply (here: float64): equal to XLA's transpose and to finite differences."""
    from jax.test_util import check_grads

    from ematch_jax.model import layers

    calls = []
    real = layers.conv_weight_grad_taps
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(size=(n, 7, 10, ci)))
        w = jnp.asarray(rng.normal(size=(k, k, ci, co)) / np.sqrt(k * k * ci))
        dy = jnp.asarray(rng.normal(size=(n, 7, 10, co)))
        dn = jax.lax.conv_dimension_numbers(x.shape, w.shape, ("NHWC", "HWIO", "NHWC"))
        pad = ((k // 2, k // 2),) * 2

        def ours(x, w):
            return layers.conv_general_dilated(x, w, (1, 1), pad, dimension_numbers=dn)

        def ref(x, w):
            return jax.lax.conv_general_dilated(x, w, (1, 1), pad, dimension_numbers=dn)

        try:
            layers.conv_weight_grad_taps = lambda *a, **kw: calls.append(a[0].shape) or real(*a, **kw)
            out, vjp = jax.vjp(ours, x, w)
            gx, gw = vjp(dy)
        finally:
            layers.conv_weight_grad_taps = real
        np.testing.assert_array_equal(out, ref(x, w))
        assert calls == [x.shape]  # the GEMM path was taken
        assert layers.taps_weight_grad_pays(ci, co) and not layers.taps_weight_grad_pays(64, 32)
        rx, rw = jax.vjp(ref, x, w)[1](dy)
        chex.assert_trees_all_close((gx, gw), (rx, rw), atol=1e-10)
        check_grads(ours, (x, w), order=1, modes=("rev",))
        # strided, small or 'VALID' convolutions go to lax unchanged
        small = jnp.zeros((1, 5, 5, 3))
        assert layers.conv_general_dilated(small, jnp.ones((3, 3, 3, 4)), (2, 2), "VALID",
                                           dimension_numbers=jax.lax.conv_dimension_numbers(
                                               small.shape, (3, 3, 3, 4), ("NHWC", "HWIO", "NHWC"))).shape == (1, 2, 2, 4)
