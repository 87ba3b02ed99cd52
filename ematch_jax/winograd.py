"""3x3 stride-1 'same' convolutions by Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, 2016), for
float32 NHWC on CPUs with the native kernels.

A direct 3x3 convolution multiplies 36 times per 2 x 2 output tile and channel pair; F(2x2, 3x3) multiplies
16 times: it transforms each overlapping 4 x 4 input tile ``d`` to ``B^T d B`` and each kernel ``g`` to
``G g G^T``, multiplies them elementwise, which over the channels is 16 matrix products
``(tiles, Ci) @ (Ci, Co)``, and transforms each product back with ``A^T m A``. The transforms add and
subtract only (``B``, ``A``) or halve (``G``), so in float32 the result is as close to the exact
convolution as the direct one: relative to the output's largest value, 1.5e-6 against the direct
convolution's 0.9e-6, measured against float64 on the refinement's 384 -> 128 at 72x96.

Why: the 3x3 convolutions (the TRN's, the refinement's and the upsampler's; forward, input and kernel
gradients) took about 10.6 of the 18 s of op time in a profile of the paper model's flow train step at
288x384 on the 2-core CPU. XLA:CPU runs the 16 products as one batched matrix product at its matmul
speed; the input transform, a strided gather that XLA runs at 55-75 ms for (72, 96, 384), is the native
kernel ``ematch_jax/native/winograd.cc`` (2-4 ms), as is the output transform's transpose (the kernel
gradient's, 5.6-8.3 -> 2.9 ms); the kernel gradient's 16 products are the native ``matmul_tn``. Measured
on the 2-core AVX2 machine, float32 (``python experiments/bench_winograd.py``): see :data:`MEASURED`.

The derivatives are Winograd convolutions too: the input gradient is the same transform of ``dy`` with the
kernel turned by 180 degrees and its channels swapped, the kernel gradient is ``G^T (V^T dM) G`` with
``V`` the input's transform and ``dM = A dy A^T`` the output transform's transpose.

Functions: :func:`input_transform` (native), :func:`output_transform`, :func:`output_transform_transpose` (native),
:func:`kernel_transform`, :func:`kernel_transform_transpose`, :func:`conv3x3` (with its ``custom_vjp``)
and :func:`pays` (where the layers use it).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from ematch_jax import native

__all__ = ["available", "conv3x3", "input_transform", "kernel_transform", "kernel_transform_transpose",
           "output_transform", "output_transform_transpose", "output_transform_transpose_xla", "pays", "supports",
           "TARGET", "OUTPUT_TRANSPOSE_TARGET"]

TARGET = "ematch_jax_winograd_input_f32"
OUTPUT_TRANSPOSE_TARGET = "ematch_jax_winograd_output_transpose_f32"
#: the output transform's transpose (the kernel gradient's dM) with the native kernel (else XLA's adds and stack)
NATIVE_OUTPUT_TRANSPOSE = True
#: the kernel gradient's 16 products ``V^T dM`` with the native ``matmul_tn`` (else XLA's batched dot)
NATIVE_WEIGHT_PRODUCT = True
THREADS = 16  # at most this many threads (the caller's and XLA's pool threads) for the input transform

#: B^T, G and A^T of F(2x2, 3x3)
BT = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32)
G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)
AT = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32)

#: Smallest pixel count (N H W) and channel product (Ci Co) where the Winograd forward (and input gradient)
#: beats XLA's convolution, and those where its kernel gradient (the 16 products with the native matmul_tn of
#: :mod:`ematch_jax.model.conv_weight_grad_cpu`) beats the native direct kernel
#: (ematch_jax/native/conv_weight_grad.cc). See MEASURED.
MIN_PIXELS = 6912
MIN_CHANNELS = 32 * 32
MIN_PIXELS_WEIGHT_GRAD = 1728
MIN_CHANNELS_WEIGHT_GRAD = 96 * 96

#: (N, H, W, Ci, Co): forward XLA / Winograd ms, kernel gradient native direct / Winograd ms; 2-core AVX2
#: machine, medians of 3 interleaved rounds (``python experiments/bench_winograd.py --rounds 3``, 2026-12-17,
#: the kernel gradient's products with matmul_tn; with XLA's batched dot 96 -> 96 at 2x72x96 had been
#: 15.1 / 16.6 ms and 384 -> 256 at 1x72x96 123.6 / 65.0 ms)
MEASURED = {
    (2, 144, 192, 64, 32): ((17.0, 12.8), (21.2, 35.8)),
    (2, 144, 192, 48, 48): ((20.1, 14.7), (28.7, 30.3)),
    (2, 144, 192, 64, 64): ((38.3, 21.4), (33.3, 58.0)),
    (2, 144, 192, 48, 24): ((10.1, 8.4), (14.3, 20.7)),
    (2, 144, 192, 48, 32): ((12.9, 11.8), (16.7, 22.5)),
    (2, 144, 192, 32, 32): ((12.4, 8.7), (13.1, 20.3)),
    (2, 144, 192, 64, 24): ((13.3, 10.3), (17.1, 30.6)),
    (2, 72, 96, 96, 96): ((18.7, 12.6), (19.9, 16.8)),
    (2, 72, 96, 64, 48): ((9.2, 4.7), (10.0, 11.9)),
    (1, 72, 96, 384, 256): ((87.6, 57.2), (84.8, 56.6)),
    (1, 72, 96, 384, 128): ((39.5, 30.9), (48.4, 34.4)),
    (1, 72, 96, 256, 192): ((77.0, 48.2), (72.3, 56.2)),
    (1, 72, 96, 256, 126): ((36.5, 29.9), (45.5, 29.8)),
    (1, 72, 96, 128, 256): ((31.9, 20.7), (37.7, 28.9)),
    (1, 72, 96, 130, 256): ((32.2, 21.3), (32.7, 23.6)),
    (1, 72, 96, 128, 64): ((8.8, 7.1), (9.4, 12.2)),
    (1, 36, 48, 384, 256): ((24.1, 24.1), (36.2, 26.1)),
    (1, 36, 48, 384, 128): ((15.2, 11.9), (18.3, 11.6)),
    (1, 36, 48, 256, 192): ((16.9, 15.4), (28.1, 17.1)),
    (1, 36, 48, 128, 256): ((9.5, 9.4), (13.3, 9.6)),
    (2, 36, 48, 128, 128): ((12.3, 9.3), (13.1, 12.5)),
    (1, 36, 48, 128, 64): ((3.2, 2.9), (2.2, 3.6)),
}


def available() -> bool:
    """Whether the native input transform can run here (:func:`ematch_jax.native.available`)."""
    return native.available()


def supports(x_shape, w_shape, dtype) -> bool:
    """Whether :func:`conv3x3` applies: float32, ``x (N, H, W, Ci)`` with H and W even, ``w (3, 3, Ci, Co)``."""
    return (len(x_shape) == 4 and tuple(w_shape[:2]) == (3, 3) and x_shape[1] % 2 == 0 and x_shape[2] % 2 == 0
            and jnp.dtype(dtype) == jnp.float32)


def pays(x_shape, w_shape) -> tuple[bool, bool]:
    """``(forward, weight_grad)``: whether the Winograd forward (and input gradient), and the Winograd kernel
    gradient, are faster than the direct ones for ``x (N, H, W, Ci)``, ``w (3, 3, Ci, Co)`` (:data:`MEASURED`)."""
    n, h, w, ci = x_shape
    channels, pixels = ci * w_shape[-1], n * h * w
    return (pixels >= MIN_PIXELS and channels >= MIN_CHANNELS,
            pixels >= MIN_PIXELS_WEIGHT_GRAD and channels >= MIN_CHANNELS_WEIGHT_GRAD)


def input_transform(x: jax.Array) -> jax.Array:
    """``B^T d B`` of every 4 x 4 tile ``d`` at stride 2 of ``x`` zero-padded by one pixel.

    Args:
      x: ``(N, H, W, C)`` float32, H and W even.

    Returns:
      ``(16, N * H/2 * W/2, C)``: ``[4 p + q, (n H/2 + i) W/2 + j, c] = (B^T d_{n,i,j,c} B)[p, q]`` where
      ``d_{n,i,j,c}[a, b] = x[n, 2i + a - 1, 2j + b - 1, c]`` (zero outside). Native (:func:`available`).
    """
    n, h, w, c = x.shape
    if not supports(x.shape, (3, 3, c, 1), x.dtype):
        raise ValueError(f"ematch_jax/winograd.py: input_transform needs float32 (N, H, W, C) with H and W even; "
                         f"got {x.shape} {x.dtype}")
    if not available():
        raise RuntimeError(f"ematch_jax/winograd.py: the native input transform is not available "
                           f"({native.unavailable_reason()})")
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((16, n * (h // 2) * (w // 2), c), jnp.float32),
                            vmap_method="sequential")
    return call(x, threads=np.int64(THREADS))


def _combine(parts, matrix):
    """``[sum_p matrix[r, p] parts[p] for r]`` for a matrix of 0, 1 and -1: adds and subtractions only."""
    out = []
    for row in np.asarray(matrix):
        acc = None
        for coef, part in zip(row, parts):
            if coef == 0:
                continue
            if acc is None:
                acc = part if coef == 1 else -part
            else:
                acc = acc + part if coef == 1 else acc - part
        out.append(acc)
    return out


def output_transform(m: jax.Array, shape: tuple) -> jax.Array:
    """``A^T m A`` of every tile: ``m (16, N * H/2 * W/2, Co)`` -> ``y (N, H, W, Co)`` with ``shape = (N, H, W, Co)``.

    ``y[n, 2i + r, 2j + c] = sum_{p,q} AT[r, p] AT[c, q] m[4 p + q, (n H/2 + i) W/2 + j]``. XLA's adds: they
    fuse with the layer's bias (a native pass measured 1.2-1.9x slower, the bias added after it).
    """
    n, h, w, co = shape
    m = m.reshape(4, 4, n, h // 2, w // 2, co)
    rows = _combine([m[p] for p in range(4)], AT)                        # [r] (4 q, n, th, tw, co)
    y = [_combine([rows[r][q] for q in range(4)], AT) for r in range(2)]  # [r][c] (n, th, tw, co)
    y = jnp.stack([jnp.stack(y[r], axis=3) for r in range(2)], axis=2)   # (n, th, 2, tw, 2, co)
    return y.reshape(n, h, w, co)


def output_transform_transpose(dy: jax.Array) -> jax.Array:
    """The transpose of :func:`output_transform`: ``dy (N, H, W, Co)`` -> ``(16, N * H/2 * W/2, Co)``,
    ``[4 p + q, t] = sum_{r,c} AT[r, p] AT[c, q] dy[n, 2i + r, 2j + c]``. Float32 on a CPU with the native
    kernels: ``ematch_jax/native/winograd.cc``, the same bits as :func:`output_transform_transpose_xla` in one
    pass (XLA's adds and 16-way stack: 5.6 -> 2.9 ms for (2, 144, 192, 32), 8.3 -> 2.9 ms for (1, 72, 96, 384)).
    """
    n, h, w, co = dy.shape
    if h % 2 or w % 2:
        raise ValueError(f"ematch_jax/winograd.py: output_transform_transpose needs (N, H, W, C) with H and W even; "
                         f"got {dy.shape}")
    if NATIVE_OUTPUT_TRANSPOSE and dy.dtype == jnp.float32 and available() and jax.default_backend() == "cpu":
        call = jax.ffi.ffi_call(OUTPUT_TRANSPOSE_TARGET, jax.ShapeDtypeStruct((16, n * (h // 2) * (w // 2), co), jnp.float32),
                                vmap_method="sequential")
        return call(dy, threads=np.int64(THREADS))
    return output_transform_transpose_xla(dy)


def output_transform_transpose_xla(dy: jax.Array) -> jax.Array:
    """:func:`output_transform_transpose` in XLA."""
    n, h, w, co = dy.shape
    e = dy.reshape(n, h // 2, 2, w // 2, 2, co)
    cols = [_combine([e[:, :, r, :, c] for r in range(2)], AT.T) for c in range(2)]  # [c][p]
    v = [_combine([cols[c][p] for c in range(2)], AT.T) for p in range(4)]           # [p][q]
    return jnp.stack([v[p][q] for p in range(4) for q in range(4)]).reshape(16, n * (h // 2) * (w // 2), co)


def kernel_transform(w: jax.Array) -> jax.Array:
    """``G g G^T`` of every kernel: ``w (3, 3, Ci, Co)`` -> ``(16, Ci, Co)``, ``[4 p + q] = sum_{a,b} G[p, a] G[q, b] w[a, b]``."""
    g = jnp.asarray(G, w.dtype)
    return jnp.einsum("pa,abio,qb->pqio", g, w, g, precision=jax.lax.Precision.HIGHEST).reshape(16, *w.shape[2:])


def kernel_transform_transpose(du: jax.Array) -> jax.Array:
    """The transpose of :func:`kernel_transform`: ``(16, Ci, Co)`` -> ``(3, 3, Ci, Co)``."""
    g = jnp.asarray(G, du.dtype)
    return jnp.einsum("pa,pqio,qb->abio", g, du.reshape(4, 4, *du.shape[1:]), g, precision=jax.lax.Precision.HIGHEST)


def _forward(x, w, precision):
    v = input_transform(x)
    m = jnp.einsum("ktc,kco->kto", v, kernel_transform(w), precision=precision)
    return output_transform(m, x.shape[:3] + (w.shape[-1],))


def _direct(x, w, precision):
    return jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        precision=precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv3x3(x: jax.Array, w: jax.Array, precision=None, forward: bool = True, weight_grad: bool = True) -> jax.Array:
    """``lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)), ("NHWC", "HWIO", "NHWC"))`` by F(2x2, 3x3).

    Args:
      x: ``(N, H, W, Ci)`` float32, H and W even (:func:`supports`).
      w: ``(3, 3, Ci, Co)`` float32.
      precision: of the 16 products (``lax.Precision`` or None).
      forward: whether the forward and the input gradient are Winograd convolutions (else XLA's direct
        ones; see :func:`pays`).
      weight_grad: whether the kernel gradient is a Winograd product (else the direct native kernel of
        :mod:`ematch_jax.model.conv_weight_grad_cpu`).

    Returns:
      ``(N, H, W, Co)`` float32. Reverse-mode differentiable (``custom_vjp``); needs :func:`available`.
    """
    return _primal(x, w, precision, forward)


def _primal(x, w, precision, forward):
    return _forward(x, w, precision) if forward else _direct(x, w, precision)


def _conv3x3_fwd(x, w, precision, forward, weight_grad):
    return _primal(x, w, precision, forward), (x, w)


def _conv3x3_bwd(precision, forward, weight_grad, res, dy):
    x, w = res
    dy = dy.astype(x.dtype)
    if forward:
        dx = _forward(dy, jnp.transpose(w[::-1, ::-1], (0, 1, 3, 2)), precision)
    else:
        dx = jax.vjp(lambda x_: _direct(x_, w, precision), x)[1](dy)[0]
    from ematch_jax.model import conv_weight_grad_cpu  # here: ematch_jax.model's layers import this module

    if weight_grad:
        v, dm = input_transform(x), output_transform_transpose(dy)
        if NATIVE_WEIGHT_PRODUCT:
            du = conv_weight_grad_cpu.matmul_tn(v, dm)
        else:
            du = jnp.einsum("ktc,kto->kco", v, dm, precision=precision)
        dw = kernel_transform_transpose(du)
    else:
        dw = conv_weight_grad_cpu.conv_weight_grad(x, dy, (3, 3), (1, 1), ((1, 1), (1, 1)))
    return dx, dw.astype(w.dtype)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)
