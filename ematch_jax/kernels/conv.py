"""Convolutions and dense layers on a CPU: ``Ops.conv``, ``Ops.dot_general`` and ``Ops.conv_shared_input``.

Each value equals XLA's direct convolution or product to rounding; only the speed differs:

- float32 3x3 stride-1 'same' convolutions by Winograd's F(2x2, 3x3) where it pays (:mod:`.winograd`);
- other float32 convolutions with symmetric padding: XLA's forward and input gradient, the native weight
  gradient (:mod:`.weight_grad`; XLA:CPU's runs on one core);
- otherwise (float64) 'same' stride-1 convolutions with many channels: weight gradients as one GEMM per
  kernel tap (:func:`conv_weight_grad_taps`), which XLA:CPU runs faster than its weight-gradient convolution;
- strided convolutions of very few input channels (the TRN stem's 3): channels zero-padded to
  ``pad_stem_channels`` (XLA:CPU is slow on 3 channels);
- float32 NHWC dense layers: XLA's forward (it fuses with its neighbours), native input and weight gradients.

Under a mesh (``jax.set_mesh``) the operations with native kernels run per batch shard
(:func:`~ematch_jax.kernels.batch_shards.per_batch_shard`): each device's kernels see its own samples, and
the weight gradients are summed over the devices.
"""
from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from ematch_jax.kernels import native, weight_grad, winograd
from ematch_jax.kernels.batch_shards import per_batch_shard
from ematch_jax.kernels.options import CpuOptions

__all__ = ["CpuConv", "CpuDotGeneral", "conv_weight_grad_taps", "dense_native", "fused_conv_shared_input"]

_NHWC = ("NHWC", "HWIO", "NHWC")


def conv_weight_grad_taps(x: jax.Array, dy: jax.Array, kernel_hw: tuple, *, precision=None) -> jax.Array:
    """Weight gradient of a stride-1 convolution with symmetric 'same' zero padding, one GEMM per tap.

    ``dW[i, j] = sum_{n,h,w} xpad[n, h + i, w + j]^T dy[n, h, w]``, with the output laid on the padded
    input's "wide" grid so that each tap is ``x^T (Ci, N*U) @ shift(dy) (N*U, Co)`` on contiguous copies.

    Args:
      x: ``(N, H, W, Ci)``; dy: ``(N, H, W, Co)``; kernel_hw: odd ``(kh, kw)``; precision: of the dots.

    Returns:
      ``(kh, kw, Ci, Co)`` in ``x.dtype``.
    """
    n, h, w, ci = x.shape
    co = dy.shape[-1]
    kh, kw = kernel_hw
    ph, pw = kh // 2, kw // 2
    wp, hp = w + 2 * pw, h + 2 * ph
    u = hp * wp
    acc = jnp.promote_types(x.dtype, jnp.float32)
    xt = jnp.transpose(jnp.pad(x, ((0, 0), (ph, ph), (pw, pw), (0, 0))), (3, 0, 1, 2)).reshape(ci, n * u)
    dyw = jnp.pad(dy.astype(x.dtype), ((0, 0), (0, 0), (0, 2 * pw), (0, 0))).reshape(n, h * wp, co)
    maxoff = (kh - 1) * wp + (kw - 1)
    buf = jnp.pad(dyw, ((0, 0), (maxoff, u - h * wp), (0, 0)))        # buf[:, t] = dyw[:, t - maxoff]
    taps = []
    for i in range(kh):
        for j in range(kw):
            start = maxoff - (i * wp + j)
            shifted = buf[:, start:start + u].reshape(n * u, co)       # shifted[v] = dyw[v - off]
            taps.append(jnp.dot(xt, shifted, precision=precision, preferred_element_type=acc))
    return jnp.stack(taps).reshape(kh, kw, ci, co).astype(x.dtype)


def _conv(x, w, strides, padding, precision):
    return jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=_NHWC, precision=precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4, 5))
def _conv_custom_weight_grad(x, w, strides, padding, precision, weight_grad_fn):
    return _conv(x, w, strides, padding, precision)


def _cwg_fwd(x, w, strides, padding, precision, weight_grad_fn):
    return _conv(x, w, strides, padding, precision), (x, w)


def _cwg_bwd(strides, padding, precision, weight_grad_fn, res, g):
    x, w = res
    dx = jax.vjp(lambda x_: _conv(x_, w, strides, padding, precision), x)[1](g)[0]
    return dx, weight_grad_fn(x, g.astype(x.dtype), w.shape[:2]).astype(w.dtype)


_conv_custom_weight_grad.defvjp(_cwg_fwd, _cwg_bwd)


@dataclasses.dataclass(frozen=True)
class _NativeWeightGrad:
    """``(x, dy, kernel_hw) -> dW`` by the native kernel (hashable: a ``custom_vjp`` static argument)."""

    strides: tuple
    padding: tuple
    options: CpuOptions

    def __call__(self, x, dy, kernel_hw):
        o = self.options
        return weight_grad.conv_weight_grad(x, dy, kernel_hw, self.strides, self.padding, isa=o.isa,
                                            threads=o.threads, matmul_tn_1x1=o.matmul_tn_1x1)


@dataclasses.dataclass(frozen=True)
class _TapsWeightGrad:
    precision: object = None

    def __call__(self, x, dy, kernel_hw):
        return conv_weight_grad_taps(x, dy, kernel_hw, precision=self.precision)


@dataclasses.dataclass(frozen=True)
class CpuConv:
    """``lax.conv_general_dilated`` (the signature ``nnx.Conv`` calls) with the CPU forms of the module
    docstring; anything else is ``lax.conv_general_dilated`` itself."""

    options: CpuOptions

    def __call__(self, lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                 dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
        o = self.options
        plain = (
            rhs.ndim == 4 and dimension_numbers == jax.lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC)
            and not kwargs.get("preferred_element_type") and kwargs.get("out_sharding") is None
            and feature_group_count == 1 and not isinstance(padding, str)
            and tuple(lhs_dilation or (1, 1)) == (1, 1) and tuple(rhs_dilation or (1, 1)) == (1, 1))
        if not plain:
            return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                                rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                                feature_group_count=feature_group_count, precision=precision,
                                                **kwargs)
        strides = tuple(int(s) for s in window_strides)
        pads = tuple(tuple(int(q) for q in p) for p in padding)
        kh, kw, ci, co = rhs.shape
        if ci < o.pad_stem_channels and strides != (1, 1):
            extra = o.pad_stem_channels - ci
            lhs = jnp.pad(lhs, ((0, 0), (0, 0), (0, 0), (0, extra)))
            rhs = jnp.pad(rhs, ((0, 0), (0, 0), (0, extra), (0, 0)))
            ci = o.pad_stem_channels
        f32 = lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32
        if (f32 and o.winograd and strides == (1, 1) and pads == ((1, 1), (1, 1))
                and winograd.supports(lhs.shape, rhs.shape, lhs.dtype)):
            forward_pays, weight_grad_pays = winograd.pays(lhs.shape, rhs.shape, o)
            if forward_pays or (weight_grad_pays and o.native_weight_grad):
                kernel_grad = weight_grad_pays and o.native_weight_grad
                return per_batch_shard(lambda x, w: winograd.conv3x3(x, w, precision, forward_pays, kernel_grad, o),
                                       lhs, rhs, batched=(True, False))
        symmetric = all(a == b for a, b in pads)
        if f32 and o.native_weight_grad and symmetric:
            grad_fn = _NativeWeightGrad(strides, pads, o)
            return per_batch_shard(lambda x, w: _conv_custom_weight_grad(x, w, strides, pads, precision, grad_fn),
                                   lhs, rhs, batched=(True, False))
        same = pads == ((kh // 2, kh // 2), (kw // 2, kw // 2))
        if (not f32 and kh * kw > 1 and strides == (1, 1) and kh % 2 == 1 and kw % 2 == 1 and same
                and (ci * co >= o.taps_weight_grad_min_channels or co % 32 != 0)):
            return _conv_custom_weight_grad(lhs, rhs, strides, pads, precision, _TapsWeightGrad(precision))
        return _conv(lhs, rhs, strides, pads, precision)


def dense_native(x: jax.Array, w: jax.Array, *, transpose: bool = False, isa: str, threads: int = 16) -> jax.Array:
    """``x (N, Ci) @ w (Ci, Co)`` -> ``(N, Co)`` float32 by the native kernel (``native/dense.cc``); with
    ``transpose``, ``x @ w.T`` for ``w (Co, Ci)`` (an input gradient, without transposing ``w`` in XLA)."""
    co = w.shape[0] if transpose else w.shape[1]
    call = jax.ffi.ffi_call(native.target("ematch_jax_dense_f32", isa), jax.ShapeDtypeStruct((x.shape[0], co), jnp.float32),
                            vmap_method="sequential")
    return call(x, w, transpose=bool(transpose), threads=np.int64(threads))


def _dense(x, w, precision):
    return jax.lax.dot_general(x, w, (((x.ndim - 1,), (0,)), ((), ())), precision=precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _dense_native_grads(x, w, precision, options):
    return _dense(x, w, precision)


def _dng_fwd(x, w, precision, options):
    return _dense(x, w, precision), (x, w)


def _dng_bwd(precision, options, res, g):
    x, w = res
    g = g.astype(x.dtype)
    o = options
    if o.native_dense_grad:
        dx = dense_native(g.reshape(-1, g.shape[-1]), w, transpose=True, isa=o.isa, threads=o.threads).reshape(x.shape)
    else:
        dx = jax.vjp(lambda x_: _dense(x_, w, precision), x)[1](g)[0]
    dw = weight_grad.conv_weight_grad(x, g, (1, 1), (1, 1), ((0, 0), (0, 0)), isa=o.isa, threads=o.threads,
                                      matmul_tn_1x1=o.matmul_tn_1x1)
    return dx, dw[0, 0].astype(w.dtype)


_dense_native_grads.defvjp(_dng_fwd, _dng_bwd)


@dataclasses.dataclass(frozen=True)
class CpuDotGeneral:
    """``lax.dot_general`` (the signature ``nnx.Linear`` calls): for float32 NHWC ``lhs (N, H, W, Ci)`` times
    ``rhs (Ci, Co)``, XLA's product with native derivatives (where ``options.native_weight_grad``); anything
    else is ``lax.dot_general`` itself."""

    options: CpuOptions

    def __call__(self, lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kwargs):
        dims = tuple(tuple(tuple(int(i) for i in axes) for axes in pair) for pair in dimension_numbers)
        if (self.options.native_weight_grad and lhs.ndim == 4 and rhs.ndim == 2 and dims == (((3,), (0,)), ((), ()))
                and preferred_element_type is None and kwargs.get("out_sharding") is None
                and lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32):
            return per_batch_shard(lambda x, w: _dense_native_grads(x, w, precision, self.options), lhs, rhs,
                                   batched=(True, False))
        return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                                   preferred_element_type=preferred_element_type, **kwargs)


def fused_conv_shared_input(layers, x: jax.Array) -> list:
    """``[layer(x) for layer in layers]`` as one convolution with the kernels (and biases) concatenated along
    the output channels (XLA:CPU runs the wider one faster; each channel is the same sum). The layers must
    share kernel size, strides, padding, input width, ``use_bias``, dtype and precision."""
    first = layers[0]
    for other in layers[1:]:
        same = (other.kernel_size == first.kernel_size and other.strides == first.strides
                and other.padding == first.padding and other.in_features == first.in_features
                and other.use_bias == first.use_bias and other.dtype == first.dtype
                and other.precision == first.precision)
        if not same:
            raise ValueError("fused_conv_shared_input needs convolutions of the same geometry")
    dtype = first.dtype or x.dtype
    kernel = jnp.concatenate([jnp.asarray(layer.kernel[...], dtype) for layer in layers], axis=-1)
    padding = first.padding
    if not isinstance(padding, str):
        padding = tuple(tuple(p) for p in padding)
    x = x.astype(dtype)
    y = first.conv_general_dilated(
        x, kernel, tuple(first.strides), padding,
        dimension_numbers=jax.lax.conv_dimension_numbers(x.shape, kernel.shape, _NHWC), precision=first.precision)
    if first.use_bias:
        y = y + jnp.concatenate([jnp.asarray(layer.bias[...], dtype) for layer in layers])
    splits = np.cumsum([layer.out_features for layer in layers])[:-1]
    return jnp.split(y, splits, axis=-1)
