"""The native CPU attention kernels (ematch_jax/kernels/native/attention.cc), forward and backward, against XLA's
softmax attention, and ``cpu_ops()``'s attention (``CpuAttention``, ``CpuWindowAttention``) that calls them."""
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import need_native_kernels

from ematch_jax.kernels import CpuOptions, cpu_ops, native
from ematch_jax.kernels import attention as KA
from ematch_jax.model import attention as A

NATIVE_TARGET = "ematch_jax_attention_f32"
NATIVE_BWD_TARGET = "ematch_jax_attention_bwd_f32"


def _reference(q, k, v, mask=None):
    s = jnp.einsum("glc,gmc->glm", q, k) / math.sqrt(q.shape[-1])
    if mask is not None:
        s = (s.reshape(-1, mask.shape[0], *s.shape[1:]) + mask).reshape(s.shape)
    return jnp.einsum("glm,gmc->glc", jax.nn.softmax(s, axis=-1), v)


def _rows_attention(q, k, v, q_rows, k_rows, mask=None):
    """XLA's attention on feature rows, the contract of ``kernels.attention.native_attention`` (gathers, a scatter)."""
    g, l = q_rows.shape
    m, c = k_rows.shape[1], q.shape[-1]
    s = jnp.einsum("glc,gmc->glm", q[q_rows], k[k_rows]) / math.sqrt(c)
    s = s.astype(jnp.promote_types(s.dtype, jnp.float32))
    if mask is not None:
        s = (s.reshape(g // mask.shape[0], mask.shape[0], l, m) + jnp.asarray(mask, s.dtype)).reshape(s.shape)
    out = jnp.einsum("glm,gmc->glc", jax.nn.softmax(s, axis=-1).astype(v.dtype), v[k_rows])
    return jnp.zeros_like(q).at[q_rows.reshape(-1)].set(out.reshape(-1, c))


@pytest.mark.parametrize("g,l,m,c,w", [
    (1, 1, 1, 1, 0),          # one query, one key
    (3, 7, 11, 5, 0),         # remainders of every tile (6 queries, 64 keys, 16 channels)
    (4, 50, 70, 20, 2),       # masked, 2 windows per image
    (2, 53, 300, 128, 1),     # the model's width, more keys than a 256-key block
    (2, 97, 129, 33, 0),      # query blocks of 48 and a partial one
])
def test_kernel_equals_softmax_attention(g, l, m, c, w):
    isa = need_native_kernels()
    rng = np.random.default_rng(0)
    q, k, v = (jnp.asarray(rng.normal(size=s) * 2, jnp.float32) for s in ((g, l, c), (g, m, c), (g, m, c)))
    mask = jnp.asarray(np.where(rng.random((w, l, m)) < 0.3, -100.0, 0.0), jnp.float32) if w else None
    # rows in a shuffled order: group g's query i is row qr[g, i] of q and of the output
    qr = rng.permutation(g * l).astype(np.int32).reshape(g, l)
    kr = rng.permutation(g * m).astype(np.int32).reshape(g, m)
    run = jax.jit(lambda q, k, v: KA.native_attention(  # noqa: E731
        q.reshape(-1, c)[np.argsort(qr.ravel())], k.reshape(-1, c)[np.argsort(kr.ravel())],
        v.reshape(-1, c)[np.argsort(kr.ravel())], qr, kr, mask, isa=isa)[qr.ravel()].reshape(g, l, c))
    out = run(q, k, v)
    chex.assert_shape(out, (g, l, c))
    chex.assert_type(out, jnp.float32)
    with jax.enable_x64(True):
        ref = _reference(*(jnp.asarray(t, jnp.float64) for t in (q, k, v)),
                         None if mask is None else jnp.asarray(mask, jnp.float64))
    np.testing.assert_allclose(out, ref, atol=2e-5, rtol=1e-5)
    np.testing.assert_array_equal(out, run(q, k, v))  # fixed order of operations


def _text(fn, *args):
    return jax.jit(fn).lower(*args).as_text()


@pytest.mark.parametrize("g,l,m,c,w", [
    (1, 1, 1, 1, 0),
    (3, 7, 11, 5, 0),         # tile remainders
    (4, 50, 70, 20, 2),       # masked
    (2, 97, 129, 33, 0),      # query blocks of 48 and a partial one
    (2, 400, 400, 16, 0),     # a large group: query blocks in 8 fixed parts, added in order
    (2, 390, 370, 24, 1),     # a large masked group, parts of unequal block counts
])
def test_kernel_gradients_equal_float64_reference(g, l, m, c, w):
    """The backward kernel (recomputing P from the forward's log-sum-exp) against float64 XLA autodiff
    of the same attention, rows shuffled; the same bits on every call."""
    isa = need_native_kernels()
    rng = np.random.default_rng(2)
    q, k = (jnp.asarray(rng.normal(size=(n, c)) * 2, jnp.float32) for n in (g * l, g * m))
    v = jnp.asarray(rng.normal(size=(g * m, c)), jnp.float32)
    ct = jnp.asarray(rng.normal(size=(g * l, c)), jnp.float32)
    mask = np.where(rng.random((w, l, m)) < 0.3, -100.0, 0.0).astype(np.float32) if w else None
    qr = rng.permutation(g * l).astype(np.int32).reshape(g, l)
    kr = rng.permutation(g * m).astype(np.int32).reshape(g, m)
    grad = jax.jit(jax.grad(lambda *a: jnp.vdot(KA.native_attention(*a, qr, kr, mask, isa=isa), ct),
                            argnums=(0, 1, 2)))
    assert native.target(NATIVE_BWD_TARGET, isa) in grad.lower(q, k, v).as_text()
    ours = grad(q, k, v)
    with jax.enable_x64(True):
        m64 = None if mask is None else mask.astype(np.float64)
        ref = jax.grad(lambda *a: jnp.vdot(_rows_attention(*a, qr, kr, m64), jnp.asarray(ct, jnp.float64)),
                       argnums=(0, 1, 2))(*(jnp.asarray(t, jnp.float64) for t in (q, k, v)))
    for a, b in zip(ours, ref):
        chex.assert_type(a, jnp.float32)
        np.testing.assert_allclose(a, b, atol=1e-5 * max(1.0, float(np.max(np.abs(b)))), rtol=1e-4)
    for a, b in zip(ours, grad(q, k, v)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.quick
def test_row_tables_must_list_every_row_once():
    """Key rows shared by several groups (or not listed): the native attention refuses them (it is native in
    both passes, and its backward needs each key in one group); the model's attention never makes them."""
    isa = need_native_kernels()
    rng = np.random.default_rng(3)
    q = jnp.asarray(rng.normal(size=(12, 8)), jnp.float32)
    k, v = (jnp.asarray(rng.normal(size=(10, 8)), jnp.float32) for _ in range(2))
    qr = np.arange(12, dtype=np.int32).reshape(3, 4)
    kr = np.array([[0, 1, 2], [2, 3, 4], [7, 8, 9]], np.int32)  # row 2 twice, rows 5 and 6 never
    with pytest.raises(ValueError, match="k_rows must list each of the 10 rows once"):
        KA.native_attention(q, k, v, qr, kr, isa=isa)
    with pytest.raises(ValueError, match="q_rows must list each of the 12 rows once"):
        KA.native_attention(q, k, v, qr[:, :3], kr, isa=isa)


@pytest.mark.parametrize("shift", [False, True])
def test_cpu_ops_attention_uses_kernels(shift):
    """``CpuWindowAttention`` / ``CpuAttention`` run forward and backward with the kernels (XLA's values and
    gradients to float32 rounding); ``CpuOptions(native_attention=False)`` runs XLA in both passes (the
    former ``NATIVE_BACKWARD=False`` had a native forward with XLA's derivatives: that mix no longer exists),
    with XLA's gradients; float64 and ``Ops()`` give XLA's programs."""
    isa = need_native_kernels()
    forward_target, backward_target = native.target(NATIVE_TARGET, isa), native.target(NATIVE_BWD_TARGET, isa)
    ops, xla_ops = cpu_ops(CpuOptions(isa=isa)), cpu_ops(CpuOptions(isa=isa, native_attention=False))
    assert isinstance(ops.attention, KA.CpuAttention) and isinstance(ops.window_attention, KA.CpuWindowAttention)
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.normal(size=(2, 16, 24, 32)), jnp.float32) for _ in range(3))
    flat = tuple(t.reshape(2, -1, 32) for t in (q, k, v))
    win = lambda o: lambda *a: o.window_attention(*a, splits=2, shift=shift)  # noqa: E731
    xla_win = lambda *a: A.window_attention(*a, splits=2, shift=shift)  # noqa: E731
    loss = lambda f: lambda *a: jnp.sum(jnp.sin(f(*a)))  # noqa: E731
    for make, xla, args in ((win, xla_win, (q, k, v)), (lambda o: o.attention, A.full_attention, flat)):
        ours = make(ops)
        np.testing.assert_allclose(jax.jit(ours)(*args), jax.jit(xla)(*args), atol=2e-6, rtol=1e-5)
        assert forward_target in _text(ours, *args)
        grad, xla_grad = (jax.grad(loss(f), argnums=(0, 1, 2)) for f in (ours, xla))
        assert backward_target in _text(grad, *args)
        want = jax.jit(xla_grad)(*args)
        for a, b in zip(jax.jit(grad)(*args), want):
            np.testing.assert_allclose(a, b, atol=2e-6, rtol=1e-5)
        plain = make(xla_ops)
        grad = jax.grad(loss(plain), argnums=(0, 1, 2))
        text = _text(grad, *args) + _text(plain, *args)
        assert NATIVE_BWD_TARGET not in text and NATIVE_TARGET not in text
        np.testing.assert_allclose(jax.jit(plain)(*args), jax.jit(xla)(*args), atol=1e-6, rtol=1e-6)
        for a, b in zip(jax.jit(grad)(*args), want):
            np.testing.assert_allclose(a, b, atol=1e-6, rtol=1e-6)
        with jax.enable_x64(True):
            assert NATIVE_TARGET not in _text(ours, *(jnp.asarray(t, jnp.float64) for t in args))


@pytest.mark.quick
def test_window_rows_are_the_rolled_windows():
    """window_rows lists the pixels of split_windows(roll(x)) in its order, each pixel once."""
    b, h, w, k = 2, 6, 8, 2
    x = np.arange(b * h * w).reshape(b, h, w, 1)
    for shift in (False, True):
        sh, sw = ((h // k) // 2, (w // k) // 2) if shift else (0, 0)
        want = np.asarray(A.split_windows(jnp.roll(jnp.asarray(x), (-sh, -sw), axis=(1, 2)), k))[..., 0]
        rows = KA.window_rows(b, h, w, k, shift)
        np.testing.assert_array_equal(rows, want.reshape(b * k * k, -1))
        assert sorted(rows.ravel()) == list(range(b * h * w))


@pytest.mark.quick
def test_kernel_refuses_inconsistent_shapes_and_rows():
    """The kernels check what they are given themselves (called here directly, past the Python checks)."""
    isa = need_native_kernels()
    q = jnp.ones((20, 8), jnp.float32)
    rows = np.arange(20, dtype=np.int32).reshape(4, 5)
    like = lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype)  # noqa: E731
    attrs = dict(scale=np.float32(1), threads=np.int64(1))

    def run(q_, k_, v_, qr, kr, mask=None):
        call = jax.ffi.ffi_call(native.target(NATIVE_TARGET, isa), (like(q_), jax.ShapeDtypeStruct(q_.shape[:1], jnp.float32)))
        m = jnp.zeros((1, 1, 1), jnp.float32) if mask is None else mask
        return jax.block_until_ready(call(q_, k_, v_, qr, kr, m, masked=mask is not None, **attrs))

    with pytest.raises(Exception, match="do not agree"):
        run(q, jnp.ones((24, 8), jnp.float32), jnp.ones((28, 8), jnp.float32), rows, rows)
    with pytest.raises(Exception, match="do not agree"):  # 4 groups are not a whole number of 3 windows
        run(q, q, q, rows, rows, jnp.zeros((3, 5, 5), jnp.float32))
    with pytest.raises(Exception, match="outside"):
        run(q, q, q, rows, rows + 1)
    with pytest.raises(Exception, match="exactly once"):
        run(q, q, q, np.zeros((4, 5), np.int32), rows)
    # and the Python wrapper refuses bad row tables before any kernel runs
    with pytest.raises(ValueError, match="k_rows"):
        KA.native_attention(q, q, q, rows, rows + 1, isa=isa)
    # the backward kernel itself refuses key tables that give a key to no group or to two
    bwd = jax.ffi.ffi_call(native.target(NATIVE_BWD_TARGET, isa), (like(q), like(q), like(q)))
    keys = rows.copy()
    keys[0, 0] = 1
    with pytest.raises(Exception, match="every key row exactly once"):
        jax.block_until_ready(bwd(q, q, q, rows, keys, jnp.zeros((1, 1, 1), jnp.float32), q, q[:, 0], q,
                                  masked=False, **attrs))
