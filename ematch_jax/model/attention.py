"""Spatial Contextual Attention (SCA): the feature transformer of EMatch.

Each block is a self-attention layer (no FFN) followed by a cross-attention layer with FFN.
Global attention when ``splits == 1``; otherwise attention inside a ``splits x splits`` grid of
windows, odd blocks shifted by half a window (Swin) with the -100 mask. Features NHWC.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ematch_jax import native
from ematch_jax.model.layers import call_pure, dot_general, xavier_init


#: Query rows per chunk of :func:`full_attention` on CPU (``None`` or 0: never chunk). Both views'
#: rows of one chunk share its pass; the ``(B, rows, L)`` score block stays in the 2-core machine's
#: L2/L3 instead of the whole ``(B, L, L)`` matrix going through memory: at 1/8 of 480x640
#: (L = 4800, C = 128) a layer takes 175 ms instead of 265-285 ms, bit for bit the same numbers.
QUERY_CHUNK_ROWS = 320


NATIVE_TARGET = "ematch_jax_attention_f32"
NATIVE_BWD_TARGET = "ematch_jax_attention_bwd_f32"
NATIVE_THREADS = 16  # at most this many threads (the caller's and XLA's pool threads) per call
#: Whether the native attention's derivatives come from the native backward kernel (True) or from
#: XLA's programs for the same attention (False: the forward pass of training is then XLA's too).
NATIVE_BACKWARD = True


def native_applies(q: jax.Array) -> bool:
    """Whether attention on ``q`` runs with the native kernels (``ematch_jax/native/attention.cc``):
    on CPU, float32, where :func:`ematch_jax.native.available`. The forward kernel also returns each
    query's log-sum-exp; the backward kernel recomputes the probabilities from it block by block
    (flash-attention style), so neither pass writes a score matrix to memory.

    Why: XLA:CPU runs the score, softmax and weighting as separate kernels through memory; the fused
    kernel keeps a block of scores in L2. At 1/8 of 480x640, (2, 4800, 4800, 128): 180-190 -> 142-147 ms
    a layer; 8x8 shifted windows at 1/4, (128, 300, 300, 128): 90 -> 46 ms (2 cores, a slow hour).
    """
    return q.dtype == jnp.float32 and jax.default_backend() == "cpu" and native.available()


def _rows_attention(q, k, v, q_rows, k_rows, mask=None):
    """XLA's attention on feature rows, the contract of :func:`_native_attention` (gathers and a scatter)."""
    g, l = q_rows.shape
    m, c = k_rows.shape[1], q.shape[-1]
    s = jnp.einsum("glc,gmc->glm", q[q_rows], k[k_rows]) / math.sqrt(c)
    s = s.astype(jnp.promote_types(s.dtype, jnp.float32))
    if mask is not None:
        s = (s.reshape(g // mask.shape[0], mask.shape[0], l, m) + jnp.asarray(mask, s.dtype)).reshape(s.shape)
    out = jnp.einsum("glm,gmc->glc", jax.nn.softmax(s, axis=-1).astype(v.dtype), v[k_rows])
    return jnp.zeros_like(q).at[q_rows.reshape(-1)].set(out.reshape(-1, c))


def _native_attention(q, k, v, q_rows, k_rows, mask=None):
    """The kernels on feature rows: ``q (Nq, C)``, ``k, v (Nk, C)``; ``q_rows (G, L)``, ``k_rows (G, M)``
    int32 arrays (numpy: they are part of the program), the rows of group ``g``'s queries and keys
    (``q_rows`` lists every row of ``q`` once); ``mask (W, L, M)`` added to group ``g``'s scores as
    ``mask[g % W]`` (or None). Returns ``(Nq, C)``: row ``q_rows[g, i]`` is that query's attention over
    its group's keys, scale ``1/sqrt(C)``.

    Differentiable (reverse mode): with the native backward kernel where :data:`NATIVE_BACKWARD` and
    ``k_rows`` lists every row of ``k`` once (each key in one group: windows, or images), else with
    XLA's derivatives of :func:`_rows_attention`.
    """
    if not native.available():
        raise RuntimeError(f"ematch_jax/model/attention.py: native kernels not available ({native.unavailable_reason()})")
    q_rows, k_rows = np.asarray(q_rows, np.int32), np.asarray(k_rows, np.int32)
    m = np.zeros((1, 1, 1), np.float32) if mask is None else np.asarray(mask, np.float32)
    attrs = dict(scale=np.float32(1 / math.sqrt(q.shape[-1])), masked=mask is not None,
                 threads=np.int64(NATIVE_THREADS))
    like = lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype)  # noqa: E731

    def forward(q_, k_, v_):  # (out, lse): lse (Nq,) each query's log-sum-exp of its masked, scaled scores
        call = jax.ffi.ffi_call(NATIVE_TARGET, (like(q_), jax.ShapeDtypeStruct(q_.shape[:1], jnp.float32)),
                                vmap_method="sequential")
        return call(q_, k_, v_, q_rows, k_rows, m, **attrs)

    keys_once = k_rows.size == k.shape[0] and np.array_equal(np.sort(k_rows, axis=None), np.arange(k.shape[0]))
    if not (NATIVE_BACKWARD and keys_once):
        xla = lambda q_, k_, v_: _rows_attention(q_, k_, v_, q_rows, k_rows, mask)  # noqa: E731
        return _native_primal(xla, lambda *a: forward(*a)[0])(q, k, v)

    @jax.custom_vjp
    def attention(q_, k_, v_):
        return forward(q_, k_, v_)[0]

    def fwd(q_, k_, v_):
        out, lse = forward(q_, k_, v_)
        return out, (q_, k_, v_, out, lse)

    def bwd(res, g):
        q_, k_, v_, out, lse = res
        call = jax.ffi.ffi_call(NATIVE_BWD_TARGET, (like(q_), like(k_), like(v_)), vmap_method="sequential")
        return tuple(call(q_, k_, v_, q_rows, k_rows, m, out, lse, g.astype(jnp.float32), **attrs))

    attention.defvjp(fwd, bwd)
    return attention(q, k, v)


def _native_full_attention(q, k, v):
    b, n_q, c = q.shape
    n_k = k.shape[1]
    rows = lambda n: np.arange(b * n, dtype=np.int32).reshape(b, n)  # noqa: E731
    out = _native_attention(q.reshape(-1, c), k.reshape(-1, c), v.reshape(-1, c), rows(n_q), rows(n_k))
    return out.reshape(b, n_q, c)


def _native_primal(xla_fn, native_fn):
    """``xla_fn`` whose plain evaluation is ``native_fn`` (the same values up to float32 rounding) and
    whose derivatives are ``xla_fn``'s own."""
    @jax.custom_vjp
    def f(*args):
        return native_fn(*args)

    def fwd(*args):
        return jax.vjp(xla_fn, *args)

    def bwd(vjp, g):
        return vjp(g)

    f.defvjp(fwd, bwd)
    return f


def _attention_rows(q, k, v):
    scores = jnp.einsum("blc,bmc->blm", q, k) / math.sqrt(q.shape[-1])
    attn = jax.nn.softmax(scores.astype(jnp.promote_types(scores.dtype, jnp.float32)), axis=-1)
    return jnp.einsum("blm,bmc->blc", attn.astype(v.dtype), v)


def full_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, chunk_rows: int | None = -1) -> jax.Array:
    """Single-head softmax attention: ``q (B, L, C)``, ``k, v (B, M, C)`` -> ``(B, L, C)``, scale
    ``1/sqrt(C)``.

    ``chunk_rows``: compute the queries in chunks of about this many rows with ``lax.map`` (each
    row's arithmetic is unchanged, so the values agree to the order XLA's matrix product sums in for
    another row count: bitwise on the AVX-512 CPUs measured, within a few float32 ulps on AVX2; the
    backward pass runs chunk by chunk too). ``-1`` (default): where :func:`native_applies`, the native kernel (derivatives from
    the chunks), else :data:`QUERY_CHUNK_ROWS` on CPU, one pass elsewhere (GPUs and TPUs run the
    whole matrix in one kernel); ``None`` or 0: one pass.
    """
    if chunk_rows == -1 and native_applies(q):
        if NATIVE_BACKWARD:
            return _native_full_attention(q, k, v)
        return _native_primal(lambda q_, k_, v_: full_attention(q_, k_, v_, chunk_rows=QUERY_CHUNK_ROWS),
                              _native_full_attention)(q, k, v)
    if chunk_rows == -1:
        chunk_rows = QUERY_CHUNK_ROWS if jax.default_backend() == "cpu" else None
    b, n_q, c = q.shape
    if not chunk_rows or n_q < 2 * chunk_rows:
        return _attention_rows(q, k, v)
    chunks = -(-n_q // chunk_rows)
    rows = -(-n_q // chunks)
    pad = chunks * rows - n_q  # padded query rows attend like any other and are dropped
    qc = jnp.pad(q, ((0, 0), (0, pad), (0, 0))) if pad else q
    qc = qc.reshape(b, chunks, rows, c).transpose(1, 0, 2, 3)
    out = jax.lax.map(lambda qi: _attention_rows(qi, k, v), qc)  # (chunks, B, rows, C)
    out = out.transpose(1, 0, 2, 3).reshape(b, chunks * rows, v.shape[-1])
    return out[:, :n_q] if pad else out


def split_windows(x: jax.Array, splits: int) -> jax.Array:
    """``(B, H, W, C)`` -> ``(B, K*K, H/K * W/K, C)``, windows in row-major order of the grid."""
    b, h, w, c = x.shape
    k = splits
    x = x.reshape(b, k, h // k, k, w // k, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, k * k, (h // k) * (w // k), c)


def merge_windows(x: jax.Array, splits: int, h: int, w: int) -> jax.Array:
    """Inverse of :func:`split_windows`: ``(B, K*K, h/K*w/K, C)`` -> ``(B, h, w, C)``."""
    b, _, _, c = x.shape
    k = splits
    x = x.reshape(b, k, k, h // k, w // k, c).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, h, w, c)


def shift_window_mask(h: int, w: int, splits: int) -> np.ndarray:
    """Swin's shifted-window attention mask: ``(K*K, L, L)`` float32 with 0 for pairs from the
    same region of the rolled image and -100 otherwise (``L = h/K * w/K``)."""
    wh, ww = h // splits, w // splits
    sh, sw = wh // 2, ww // 2
    img = np.zeros((1, h, w, 1), np.float32)
    cnt = 0
    for hs in (slice(0, -wh), slice(-wh, -sh), slice(-sh, None)):
        for ws in (slice(0, -ww), slice(-ww, -sw), slice(-sw, None)):
            img[:, hs, ws, :] = cnt
            cnt += 1
    win = img.reshape(1, splits, wh, splits, ww, 1).transpose(0, 1, 3, 2, 4, 5).reshape(-1, wh * ww)
    diff = win[:, None, :] - win[:, :, None]
    return np.where(diff != 0, -100.0, 0.0).astype(np.float32)


def window_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, splits: int,
                     shift: bool, use_native: bool | None = None) -> jax.Array:
    """Attention inside ``splits x splits`` windows; ``q, k, v (B, H, W, C)`` -> ``(B, H, W, C)``.

    With ``shift``: roll by ``-(window // 2)`` on both axes, add the -100 mask, roll back.
    ``use_native`` (default: :func:`native_applies`): the native kernels (with :data:`NATIVE_BACKWARD`
    False: derivatives XLA's).
    """
    if use_native is None:
        use_native = native_applies(q)
    if use_native:
        def run(q_, k_, v_):
            return _window_attention_native(q_, k_, v_, splits=splits, shift=shift)

        if NATIVE_BACKWARD:
            return run(q, k, v)

        def xla(q_, k_, v_):
            return window_attention(q_, k_, v_, splits=splits, shift=shift, use_native=False)

        return _native_primal(xla, run)(q, k, v)
    b, h, w, c = q.shape
    sh, sw = (h // splits) // 2, (w // splits) // 2
    if shift:
        q, k, v = (jnp.roll(t, (-sh, -sw), axis=(1, 2)) for t in (q, k, v))
    qw, kw, vw = (split_windows(t, splits) for t in (q, k, v))
    # scores with the keys first, (B, K*K, key, query), softmax over axis -2: XLA:CPU then runs the
    # three steps as separate kernels, 85 ms instead of 140-150 ms for (2, 64, 300, 128) (it fuses
    # the key-last form into one slow YNNPACK fusion); the same values up to summation order
    scores = jnp.einsum("bnmc,bnlc->bnml", kw, qw) / math.sqrt(c)
    scores = scores.astype(jnp.promote_types(scores.dtype, jnp.float32))
    if shift:
        mask = shift_window_mask(h, w, splits).transpose(0, 2, 1)
        scores = scores + jnp.asarray(mask, scores.dtype)
    attn = jax.nn.softmax(scores, axis=-2)
    out = jnp.einsum("bnml,bnmc->bnlc", attn.astype(vw.dtype), vw)
    out = merge_windows(out, splits, h, w)
    if shift:
        out = jnp.roll(out, (sh, sw), axis=(1, 2))
    return out


def window_rows(b: int, h: int, w: int, splits: int, shift: bool) -> np.ndarray:
    """The NHWC rows (``n * h * w + y * w + x``) of every window's pixels, ``(b * K * K, h/K * w/K)``
    int32: windows image-major, then row-major in the grid, pixels row-major in the window, as
    :func:`split_windows` orders them; with ``shift`` those of the image rolled by ``-(window // 2)``."""
    k = splits
    wh, ww = h // k, w // k
    sh, sw = (wh // 2, ww // 2) if shift else (0, 0)
    y = (np.arange(k)[:, None, None, None] * wh + np.arange(wh)[None, None, :, None] + sh) % h  # (K, 1, wh, 1)
    x = (np.arange(k)[None, :, None, None] * ww + np.arange(ww)[None, None, None, :] + sw) % w  # (1, K, 1, ww)
    pix = (y * w + x).reshape(k * k, wh * ww)
    return (np.arange(b)[:, None, None] * (h * w) + pix[None]).reshape(b * k * k, wh * ww).astype(np.int32)


def _window_attention_native(q, k, v, *, splits: int, shift: bool):
    # The kernel reads and writes the windows' pixels in place (no roll, split, merge): window_rows.
    b, h, w, c = q.shape
    rows = window_rows(b, h, w, splits, shift)
    mask = shift_window_mask(h, w, splits) if shift else None
    out = _native_attention(q.reshape(-1, c), k.reshape(-1, c), v.reshape(-1, c), rows, rows, mask)
    return out.reshape(b, h, w, c)


def attend(q, k, v, *, splits: int, shift: bool):
    """Global (``splits == 1``) or windowed attention on NHWC ``q, k, v`` -> NHWC."""
    if splits == 1:
        b, h, w, c = q.shape
        return full_attention(*(t.reshape(b, h * w, c) for t in (q, k, v))).reshape(b, h, w, c)
    return window_attention(q, k, v, splits=splits, shift=shift)


def gelu_erf(x: jax.Array) -> jax.Array:
    """Exact GELU as PyTorch computes it, ``x / 2 * (1 + erf(x / sqrt(2)))`` (any shape).

    Equal to ``jax.nn.gelu(x, approximate=False)`` (which uses ``erfc``) to an ulp, and cheaper on
    XLA:CPU, notably in the backward pass.
    """
    return x * jnp.asarray(0.5, x.dtype) * (1 + jax.lax.erf(x * jnp.asarray(1 / math.sqrt(2), x.dtype)))


class LayerNorm(nnx.Module):
    """``nn.LayerNorm(dim)`` over the last axis (parameters ``scale``, ``bias`` as ``nnx.LayerNorm``):
    ``(x - mean) / sqrt(var + eps) * scale + bias``, biased variance, statistics in at least float32.

    The mean and variance are matrix products with a ``1/dim`` vector rather than reductions: the
    same numbers, and XLA:CPU runs its fused reduce-and-normalise far slower than a dot.
    """

    def __init__(self, dim: int, *, epsilon: float = 1e-5, dtype=jnp.float32, param_dtype=jnp.float32,
                 rngs: nnx.Rngs | None = None):
        del rngs  # deterministic initialisation (ones, zeros)
        self.epsilon = epsilon
        self.dtype = dtype
        self.scale = nnx.Param(jnp.ones((dim,), param_dtype))
        self.bias = nnx.Param(jnp.zeros((dim,), param_dtype))

    def __call__(self, x: jax.Array) -> jax.Array:
        work = jnp.promote_types(x.dtype, jnp.float32)
        xf = x.astype(work)
        avg = jnp.full((x.shape[-1], 1), 1.0 / x.shape[-1], work)
        # HIGHEST: full float32 statistics on GPUs too (their default float32 dot is TF32)
        dot = lambda a: jnp.matmul(a, avg, precision=jax.lax.Precision.HIGHEST)  # noqa: E731
        mean = dot(xf)                                                    # (..., 1)
        centred = xf - mean
        var = dot(jnp.square(centred))
        y = centred * jax.lax.rsqrt(var + jnp.asarray(self.epsilon, work))
        y = y * self.scale[...].astype(work) + self.bias[...].astype(work)
        return y.astype(self.dtype or x.dtype)


class MLP(nnx.Module):
    """``fc2(gelu(fc1(x)))``, no biases, exact erf GELU: ``(..., 2C)`` -> ``(..., C)``."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int, *, dtype, rngs):
        kw = dict(use_bias=False, dtype=dtype, param_dtype=jnp.float32, kernel_init=xavier_init(),
                  dot_general=dot_general, rngs=rngs)
        self.fc1 = nnx.Linear(in_dim, hidden, **kw)
        self.fc2 = nnx.Linear(hidden, out_dim, **kw)

    def __call__(self, x):
        return self.fc2(gelu_erf(self.fc1(x)))


class TransformerLayer(nnx.Module):
    """One attention layer: ``m = LN1(merge(attn(Wq s, Wk t, Wv t)))``; with FFN
    ``m = LN2(mlp(cat[s, m]))``; returns ``s + m``. ``source, target (B, H, W, C)``."""

    def __init__(self, dim: int, *, ffn: bool, ffn_expansion: int = 4, dtype=jnp.float32, rngs: nnx.Rngs):
        kw = dict(use_bias=False, dtype=dtype, param_dtype=jnp.float32, kernel_init=xavier_init(),
                  dot_general=dot_general, rngs=rngs)
        self.q_proj = nnx.Linear(dim, dim, **kw)
        self.k_proj = nnx.Linear(dim, dim, **kw)
        self.v_proj = nnx.Linear(dim, dim, **kw)
        self.merge = nnx.Linear(dim, dim, **kw)
        ln = dict(epsilon=1e-5, dtype=dtype, param_dtype=jnp.float32, rngs=rngs)
        self.norm1 = LayerNorm(dim, **ln)
        self.ffn = ffn
        if ffn:
            self.mlp = MLP(2 * dim, 2 * dim * ffn_expansion, dim, dtype=dtype, rngs=rngs)
            self.norm2 = LayerNorm(dim, **ln)

    def __call__(self, source, target, *, splits: int = 1, shift: bool = False):
        m = attend(self.q_proj(source), self.k_proj(target), self.v_proj(target), splits=splits, shift=shift)
        m = self.norm1(self.merge(m))
        if self.ffn:
            m = self.norm2(self.mlp(jnp.concatenate([source, m], axis=-1)))
        return source + m


class TransformerBlock(nnx.Module):
    """Self layer (no FFN) then cross layer (FFN): ``s = self(s, s); s = cross(s, target)``.

    ``use_cross=False``: the second layer attends to ``s`` itself (the views never meet);
    ``use_self=False``: no self layer; ``use_ffn=False``: the second layer has no FFN.
    """

    def __init__(self, dim: int, *, ffn_expansion: int = 4, use_self: bool = True, use_cross: bool = True,
                 use_ffn: bool = True, dtype=jnp.float32, rngs: nnx.Rngs):
        self.use_cross = use_cross
        self.self_attn = TransformerLayer(dim, ffn=False, dtype=dtype, rngs=rngs) if use_self else None
        self.cross_attn_ffn = TransformerLayer(dim, ffn=use_ffn, ffn_expansion=ffn_expansion, dtype=dtype, rngs=rngs)

    def __call__(self, source, target, *, splits: int = 1, shift: bool = False):
        if self.self_attn is not None:
            source = self.self_attn(source, source, splits=splits, shift=shift)
        return self.cross_attn_ffn(source, target if self.use_cross else source, splits=splits, shift=shift)


class FeatureTransformer(nnx.Module):
    """The SCA stack (module ``transformer``): ``f0, f1 (B, H, W, C)`` -> attended ``f0, f1``.

    Both views share weights and run stacked, ``s = [f0; f1]``, ``t = [f1; f0]``; after every
    block ``t = swap(s)``. Block ``i`` shifts its windows when ``splits > 1`` and ``i`` is odd.
    """

    def __init__(self, dim: int, num_blocks: int, *, ffn_expansion: int = 4, use_self: bool = True,
                 use_cross: bool = True, use_ffn: bool = True, dtype=jnp.float32, rngs: nnx.Rngs):
        self.layers = nnx.List([
            TransformerBlock(dim, ffn_expansion=ffn_expansion, use_self=use_self, use_cross=use_cross,
                             use_ffn=use_ffn, dtype=dtype, rngs=rngs)
            for _ in range(num_blocks)])

    def __call__(self, f0, f1, *, splits: int = 1, remat: bool = False):
        b = f0.shape[0]
        s = jnp.concatenate([f0, f1], axis=0)
        t = jnp.concatenate([f1, f0], axis=0)
        for i, layer in enumerate(self.layers):
            shift = splits > 1 and i % 2 == 1
            if remat:
                s = call_pure(layer, lambda m, a, c, sh=shift: m(a, c, splits=splits, shift=sh), remat=True)(s, t)
            else:
                s = layer(s, t, splits=splits, shift=shift)
            t = jnp.concatenate([s[b:], s[:b]], axis=0)
        return s[:b], s[b:]
