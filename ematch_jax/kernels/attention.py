"""Attention on a CPU: the native kernels (``native/attention.cc``, forward and flash-style backward) for
float32, and for other dtypes XLA programs shaped for XLA:CPU (global attention in query chunks, window
attention with the keys first).

The forward kernel keeps a block of scores in L2 and returns each query's log-sum-exp; the backward
recomputes the probabilities from it block by block, so neither pass writes a score matrix to memory.
Windows are read and written in place through row tables (:func:`window_rows`): no rolls or copies.
Each call is native in both passes or XLA in both. Under a mesh (``jax.set_mesh``) the native calls run per
batch shard (:func:`~ematch_jax.kernels.batch_shards.per_batch_shard`), each device on its own images.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from ematch_jax.kernels import native
from ematch_jax.kernels.batch_shards import per_batch_shard
from ematch_jax.kernels.options import CpuOptions
from ematch_jax.model.attention import shift_window_mask, windowed

__all__ = ["CpuAttention", "CpuWindowAttention", "chunked_attention", "native_attention", "window_attention_keys_first",
           "window_rows"]


def native_attention(q, k, v, q_rows, k_rows, mask=None, *, isa: str, threads: int = 16):
    """The kernels on feature rows: ``q (Nq, C)``, ``k, v (Nk, C)`` float32; ``q_rows (G, L)``, ``k_rows (G, M)``
    int32 numpy arrays, the rows of group ``g``'s queries and keys (each lists every row once); ``mask (W, L, M)``
    added to group ``g``'s scores as ``mask[g % W]`` (or None). Returns ``(Nq, C)``: row ``q_rows[g, i]`` is that
    query's attention over its group's keys, scale ``1/sqrt(C)``. Reverse-mode differentiable (native backward)."""
    q_rows, k_rows = np.asarray(q_rows, np.int32), np.asarray(k_rows, np.int32)
    for name, rows, n in (("q_rows", q_rows, q.shape[0]), ("k_rows", k_rows, k.shape[0])):
        if rows.size != n or not np.array_equal(np.sort(rows, axis=None), np.arange(n)):
            raise ValueError(f"ematch_jax/kernels/attention.py: {name} must list each of the {n} rows once")
    m = np.zeros((1, 1, 1), np.float32) if mask is None else np.asarray(mask, np.float32)
    attrs = dict(scale=np.float32(1 / math.sqrt(q.shape[-1])), masked=mask is not None, threads=np.int64(threads))
    forward_target = native.target("ematch_jax_attention_f32", isa)
    backward_target = native.target("ematch_jax_attention_bwd_f32", isa)
    like = lambda t: jax.ShapeDtypeStruct(t.shape, t.dtype)  # noqa: E731

    def forward(q_, k_, v_):  # (out, lse): lse (Nq,) each query's log-sum-exp of its masked, scaled scores
        call = jax.ffi.ffi_call(forward_target, (like(q_), jax.ShapeDtypeStruct(q_.shape[:1], jnp.float32)),
                                vmap_method="sequential")
        return call(q_, k_, v_, q_rows, k_rows, m, **attrs)

    @jax.custom_vjp
    def attention(q_, k_, v_):
        return forward(q_, k_, v_)[0]

    def fwd(q_, k_, v_):
        out, lse = forward(q_, k_, v_)
        return out, (q_, k_, v_, out, lse)

    def bwd(res, g):
        q_, k_, v_, out, lse = res
        call = jax.ffi.ffi_call(backward_target, (like(q_), like(k_), like(v_)), vmap_method="sequential")
        return tuple(call(q_, k_, v_, q_rows, k_rows, m, out, lse, g.astype(jnp.float32), **attrs))

    attention.defvjp(fwd, bwd)
    return attention(q, k, v)


def _attention_rows(q, k, v):
    scores = jnp.einsum("blc,bmc->blm", q, k) / math.sqrt(q.shape[-1])
    attn = jax.nn.softmax(scores.astype(jnp.promote_types(scores.dtype, jnp.float32)), axis=-1)
    return jnp.einsum("blm,bmc->blc", attn.astype(v.dtype), v)


def chunked_attention(q: jax.Array, k: jax.Array, v: jax.Array, *, chunk_rows: int) -> jax.Array:
    """:func:`ematch_jax.model.attention.full_attention` with the queries in chunks of about ``chunk_rows``
    (``lax.map``): each chunk's ``(B, rows, M)`` score block stays in cache. Each row's arithmetic is
    unchanged. ``q (B, L, C)``, ``k, v (B, M, C)`` -> ``(B, L, C)``; ``chunk_rows`` 0: one pass."""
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


def window_attention_keys_first(q, k, v, *, splits: int, shift: bool):
    """:func:`ematch_jax.model.attention.window_attention` with the scores laid out keys first and the softmax
    over axis -2: XLA:CPU then runs the three steps as separate kernels instead of one slow fusion. NHWC."""
    return windowed(_keys_first_in_windows, q, k, v, splits=splits, shift=shift)


def _keys_first_in_windows(qw, kw, vw, mask):
    scores = jnp.einsum("bnmc,bnlc->bnml", kw, qw) / math.sqrt(qw.shape[-1])
    scores = scores.astype(jnp.promote_types(scores.dtype, jnp.float32))
    if mask is not None:
        scores = scores + jnp.asarray(mask.transpose(0, 2, 1), scores.dtype)
    attn = jax.nn.softmax(scores, axis=-2)
    return jnp.einsum("bnml,bnmc->bnlc", attn.astype(vw.dtype), vw)


def window_rows(b: int, h: int, w: int, splits: int, shift: bool) -> np.ndarray:
    """The NHWC rows (``n * h * w + y * w + x``) of every window's pixels, ``(b * K * K, h/K * w/K)`` int32:
    windows image-major, then row-major in the grid, pixels row-major in the window (as ``split_windows``);
    with ``shift`` those of the image rolled by ``-(window // 2)``."""
    k = splits
    wh, ww = h // k, w // k
    sh, sw = (wh // 2, ww // 2) if shift else (0, 0)
    y = (np.arange(k)[:, None, None, None] * wh + np.arange(wh)[None, None, :, None] + sh) % h  # (K, 1, wh, 1)
    x = (np.arange(k)[None, :, None, None] * ww + np.arange(ww)[None, None, None, :] + sw) % w  # (1, K, 1, ww)
    pix = (y * w + x).reshape(k * k, wh * ww)
    return (np.arange(b)[:, None, None] * (h * w) + pix[None]).reshape(b * k * k, wh * ww).astype(np.int32)


def _native(options: CpuOptions, dtype) -> bool:
    return options.native_attention and jnp.dtype(dtype) == jnp.float32


@dataclasses.dataclass(frozen=True)
class CpuAttention:
    """``Ops.attention`` on a CPU: native for float32 (where ``options.native_attention``), else in chunks of
    ``options.query_chunk_rows`` queries."""

    options: CpuOptions

    def __call__(self, q, k, v):
        if not _native(self.options, q.dtype):
            return chunked_attention(q, k, v, chunk_rows=self.options.query_chunk_rows)
        return per_batch_shard(self._native_call, q, k, v, batched=(True, True, True))

    def _native_call(self, q, k, v):
        b, n_q, c = q.shape
        rows = lambda n: np.arange(b * n, dtype=np.int32).reshape(b, n)  # noqa: E731
        out = native_attention(q.reshape(-1, c), k.reshape(-1, c), v.reshape(-1, c), rows(n_q), rows(k.shape[1]),
                               isa=self.options.isa, threads=self.options.threads)
        return out.reshape(b, n_q, c)


@dataclasses.dataclass(frozen=True)
class CpuWindowAttention:
    """``Ops.window_attention`` on a CPU: native for float32 (windows in place through :func:`window_rows`),
    else :func:`window_attention_keys_first`."""

    options: CpuOptions

    def __call__(self, q, k, v, *, splits: int, shift: bool):
        if not _native(self.options, q.dtype):
            return window_attention_keys_first(q, k, v, splits=splits, shift=shift)

        def run(q, k, v):
            b, h, w, c = q.shape
            rows = window_rows(b, h, w, splits, shift)
            mask = shift_window_mask(h, w, splits) if shift else None
            out = native_attention(q.reshape(-1, c), k.reshape(-1, c), v.reshape(-1, c), rows, rows, mask,
                                   isa=self.options.isa, threads=self.options.threads)
            return out.reshape(b, h, w, c)

        return per_batch_shard(run, q, k, v, batched=(True, True, True))
