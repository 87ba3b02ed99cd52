"""The refinement's correlation lookup on a CPU: every pixel's window of integer correlations in one native
call (``native/local_correlation.cc``, forward and backward) instead of one XLA gather per neighbour; the
bilinear combination is the model's (:func:`ematch_jax.model.correlation.local_correlation_lookup`). Under a
mesh (``jax.set_mesh``) it runs per batch shard (:func:`~ematch_jax.kernels.batch_shards.per_batch_shard`).
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ematch_jax.kernels import native
from ematch_jax.kernels.batch_shards import per_batch_shard
from ematch_jax.kernels.options import CpuOptions
from ematch_jax.model.correlation import local_correlation_lookup

__all__ = ["CpuCorrelation", "native_window_dots", "MAX_CHANNELS"]

MAX_CHANNELS = 256  # the kernel keeps one query row of at most this many channels in registers


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5, 6))
def native_window_dots(q, flat, base, wp: int, n: int, isa: str, threads: int = 16):
    """``out[p, a, b] = q[p] . flat[base[p] + b * wp + a]``: ``q (P, C)``, ``flat (R, C)`` float32, ``base (P,)``
    int32 -> ``(P, n, n)`` (the windows must lie inside ``flat``). Reverse-mode differentiable."""
    call = jax.ffi.ffi_call(native.target("ematch_jax_local_correlation_f32", isa),
                            jax.ShapeDtypeStruct((q.shape[0], n, n), q.dtype), vmap_method="sequential")
    return call(q, flat, base, wp=np.int64(wp), threads=np.int64(threads))


def _fwd(q, flat, base, wp, n, isa, threads):
    return native_window_dots(q, flat, base, wp, n, isa, threads), (q, flat, base)


def _bwd(wp, n, isa, threads, res, g):
    q, flat, base = res
    call = jax.ffi.ffi_call(native.target("ematch_jax_local_correlation_bwd_f32", isa),
                            (jax.ShapeDtypeStruct(q.shape, q.dtype), jax.ShapeDtypeStruct(flat.shape, flat.dtype)),
                            vmap_method="sequential")
    dq, dflat = call(g.astype(q.dtype), q, flat, base, wp=np.int64(wp), threads=np.int64(threads))
    return dq, dflat, None


native_window_dots.defvjp(_fwd, _bwd)


@dataclasses.dataclass(frozen=True)
class CpuCorrelation:
    """``Ops.correlation`` on a CPU: the native window kernel for float32 features of at most
    :data:`MAX_CHANNELS` channels (where ``options.native_correlation``), else the model's ``'taps'`` loop."""

    options: CpuOptions

    def __call__(self, f0, f1, coords, *, radius: int):
        if self.options.native_correlation and f0.dtype == jnp.float32 and f0.shape[-1] <= MAX_CHANNELS:
            isa, threads = self.options.isa, self.options.threads

            def dots(q, flat, base, wp, n):
                return native_window_dots(q, flat, base, wp, n, isa, threads)

            return per_batch_shard(lambda a, b, c: local_correlation_lookup(a, b, c, radius, window_dots=dots),
                                   f0, f1, coords, batched=(True, True, True))
        return local_correlation_lookup(f0, f1, coords, radius)
