"""Weight gradients of float32 NHWC convolutions on x86-64 CPUs: a small C++ kernel (AVX-512 or AVX2) that XLA
calls through its typed FFI (``jax.ffi``), compiled on first use (:mod:`ematch_jax.native`).

Why: XLA:CPU's own weight-gradient convolution is slow (one core, 20-40 GFLOP/s at the paper model's
training shapes), and the per-tap GEMMs of :func:`ematch_jax.model.layers.conv_weight_grad_taps` only
help wide stride-1 layers. Measured on 2 cores, float32, median of 7 (``python
experiments/bench_conv_grad.py``, 2026-12-15):

=====================================  =======  =========  ===========
weight gradient                        XLA      taps       this kernel
=====================================  =======  =========  ===========
3x3 64 -> 32 at 2x144x192              69 ms    80 ms      10.9 ms
3x3 32 -> 32 at 2x144x192              36 ms    35 ms      5.6 ms
3x3 48 -> 48 at 2x144x192              147 ms   74 ms      12.1 ms
3x3 64 -> 48, stride 2, at 2x144x192   45 ms    -          4.3 ms
7x7 16 -> 64, stride 2, at 2x288x384   161 ms   -          26 ms
3x3 96 -> 96 at 2x72x96                69 ms    30 ms      11 ms
3x3 384 -> 256 at 1x72x96              276 ms   94 ms      69 ms
3x3 256 -> 126 at 1x72x96              131 ms   46 ms      28 ms
=====================================  =======  =========  ===========

(145-216 GFLOP/s for all but the 2-channel output layers; this machine's matmul peak is about 200.)

The kernel (``ematch_jax/native/conv_weight_grad.cc``) sums in a fixed order whatever the thread
count: the same inputs give the same bits. Its other threads are tasks on XLA's own CPU thread pool.
:mod:`ematch_jax.native` builds and loads it (with the other native kernels); :func:`available`,
:func:`disabled` and :func:`unavailable_reason` are that module's.
"""
from __future__ import annotations

import numpy as np

from ematch_jax.native import available, disabled, library_path, unavailable_reason  # noqa: F401

__all__ = ["available", "conv_weight_grad", "disabled", "library_path", "matmul_tn", "unavailable_reason", "TARGET",
           "MATMUL_TN_TARGET"]

TARGET = "ematch_jax_conv_weight_grad_f32"
MATMUL_TN_TARGET = "ematch_jax_matmul_tn_f32"
#: 1x1 stride-1 weight gradients through :func:`matmul_tn` (else the convolution kernel)
MATMUL_TN_1X1 = True
ROWS = 0  # output rows per band, 0: the kernel's choice (1-4, so that a band's x rows stay in L2)
THREADS = 16  # at most this many threads (the caller's and XLA's pool threads) per call


def conv_weight_grad(x, dy, kernel_hw: tuple, strides: tuple, padding: tuple):
    """The weight gradient of ``lax.conv_general_dilated(x, w, strides, padding, ("NHWC", "HWIO", "NHWC"))``.

    Args:
      x: ``(N, H, W, Ci)`` float32.
      dy: ``(N, Ho, Wo, Co)`` float32, the cotangent of the convolution's output.
      kernel_hw: ``(kh, kw)``.
      strides: ``(sh, sw)``.
      padding: ``((ph, ph), (pw, pw))``, symmetric, with ``Ho = (H + 2 ph - kh) // sh + 1`` (same for W).

    Returns:
      ``(kh, kw, Ci, Co)`` float32. Needs :func:`available`; CPU only (an XLA custom call).
    """
    import jax

    n, h, w, ci = x.shape
    co = dy.shape[-1]
    kh, kw = kernel_hw
    (ph, ph2), (pw, pw2) = padding
    sh, sw = strides
    ho, wo = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
    if (ph, pw) != (ph2, pw2) or dy.shape != (n, ho, wo, co) or x.dtype != np.float32 or dy.dtype != np.float32:
        raise ValueError(f"ematch_jax/model/conv_weight_grad_cpu.py: conv_weight_grad needs float32 x (N, H, W, Ci), "
                         f"dy (N, Ho, Wo, Co) and symmetric padding; got x {x.shape} {x.dtype}, dy {dy.shape} "
                         f"{dy.dtype}, kernel {kernel_hw}, strides {strides}, padding {padding}")
    if not available():
        raise RuntimeError(f"ematch_jax/model/conv_weight_grad_cpu.py: kernel not available ({unavailable_reason()})")
    if (kh, kw, sh, sw, ph, pw) == (1, 1, 1, 1, 0, 0) and MATMUL_TN_1X1:
        return matmul_tn(x.reshape(1, -1, ci), dy.reshape(1, -1, co)).reshape(1, 1, ci, co)
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((kh, kw, ci, co), np.float32), vmap_method="sequential")
    return call(x, dy, sh=np.int64(sh), sw=np.int64(sw), ph=np.int64(ph), pw=np.int64(pw),
                rows=np.int64(ROWS), threads=np.int64(THREADS))


def matmul_tn(a, b):
    """``c[e] = a[e]^T b[e]`` over a long inner axis: the weight gradients of 1x1 convolutions and dense layers
    (``a = x`` and ``b = dy`` as ``(1, pixels, C)``) and of Winograd convolutions (``e`` the 16 tile positions).

    Args:
      a: ``(E, K, M)`` float32.
      b: ``(E, K, N)`` float32.

    Returns:
      ``(E, M, N)`` float32, ``c[e, i, j] = sum_k a[e, k, i] b[e, k, j]``. Needs :func:`available`; CPU only.

    Why: XLA:CPU transposes ``a`` for this product and then runs it at 40-60 GFLOP/s where the output is
    small (Winograd's 16 products of 64 -> 32 over 13824 tiles: 22.5 ms); the convolution kernel's 1x1 case
    repacks per band of rows. ``ematch_jax/native/matmul_tn.cc`` packs blocks of K as a GEMM does and sums in
    a fixed order (the same bits on any number of threads).
    """
    import jax

    if (a.ndim != 3 or b.ndim != 3 or a.shape[:2] != b.shape[:2] or a.dtype != np.float32
            or b.dtype != np.float32):
        raise ValueError(f"ematch_jax/model/conv_weight_grad_cpu.py: matmul_tn needs float32 a (E, K, M) and "
                         f"b (E, K, N); got a {a.shape} {a.dtype}, b {b.shape} {b.dtype}")
    if not available():
        raise RuntimeError(f"ematch_jax/model/conv_weight_grad_cpu.py: kernel not available ({unavailable_reason()})")
    call = jax.ffi.ffi_call(MATMUL_TN_TARGET, jax.ShapeDtypeStruct((a.shape[0], a.shape[2], b.shape[2]), np.float32),
                            vmap_method="sequential")
    return call(a, b, threads=np.int64(THREADS))
