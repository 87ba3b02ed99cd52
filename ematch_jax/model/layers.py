"""Small building blocks shared by the EMatch modules: convolutions with the release's
initialisers, parameter-free instance norm, the convolutional GRU cell and the residual block.

All tensors NHWC. Convolution kernels are HWIO (``nnx.Conv``), biases ``(O,)``.
"""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from ematch_jax import winograd

from . import conv_weight_grad_cpu


def _fans(shape) -> tuple[int, int]:
    """``(fan_in, fan_out)`` of an HWIO conv kernel or an ``(in, out)`` linear kernel."""
    rf = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
    return shape[-2] * rf, shape[-1] * rf


def _host_rng(key):
    """A NumPy generator seeded by a concrete JAX key, or None while tracing (jit / eval_shape)."""
    try:
        data = np.asarray(jax.random.key_data(key)).ravel().astype(np.uint64)
    except (jax.errors.TracerArrayConversionError, jax.errors.ConcretizationTypeError):
        return None
    return np.random.default_rng(data.tolist())


def scaled_init(scale: float, mode: str, distribution: str):
    """Variance-scaling initialiser (``var = scale / fan``), like ``jax.nn.initializers.variance_scaling``
    with ``'uniform'`` or untruncated ``'normal'``. With a concrete key the values are drawn on the
    host with NumPy (one model build would otherwise compile one XLA program per parameter shape);
    under a trace it falls back to ``jax.random``. Deterministic for a given key either way."""

    def init(key, shape, dtype=jnp.float32):
        shape = tuple(shape)
        fan_in, fan_out = _fans(shape)
        fan = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": (fan_in + fan_out) / 2}[mode]
        var = scale / max(fan, 1)
        rng = _host_rng(key)
        if distribution == "uniform":
            bound = float(np.sqrt(3 * var))
            if rng is None:
                return jax.random.uniform(key, shape, dtype, -bound, bound)
            return jnp.asarray(rng.uniform(-bound, bound, shape), dtype)
        std = float(np.sqrt(var))
        if rng is None:
            return std * jax.random.normal(key, shape, dtype)
        return jnp.asarray(rng.normal(0.0, std, shape), dtype)

    return init


def torch_default_kernel_init():
    """PyTorch's default conv/linear weight init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    return scaled_init(1.0 / 3.0, "fan_in", "uniform")


def kaiming_fan_out_init():
    """``kaiming_normal_(mode='fan_out', nonlinearity='relu')`` (the TRN's convolutions)."""
    return scaled_init(2.0, "fan_out", "normal")


def xavier_init():
    """``xavier_uniform_`` (the attention matrices)."""
    return scaled_init(1.0, "fan_avg", "uniform")


def torch_default_bias_init(fan_in: int):
    """PyTorch's default bias init: U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    bound = 1.0 / math.sqrt(max(fan_in, 1))

    def init(key, shape, dtype=jnp.float32):
        rng = _host_rng(key)
        if rng is None:
            return jax.random.uniform(key, shape, dtype, -bound, bound)
        return jnp.asarray(rng.uniform(-bound, bound, tuple(shape)), dtype)

    return init


# Weight gradients of 'same' stride-1 convolutions as one GEMM per kernel tap (CPU only, where the native
# kernel of conv_weight_grad_cpu does not apply, e.g. float64; Ci * Co at least this, or Co not a multiple
# of 32): XLA:CPU's own weight-gradient convolution runs at a third of its forward speed there.
GEMM_WEIGHT_GRAD_MIN_CHANNELS = 4096


def taps_weight_grad_pays(ci: int, co: int) -> bool:
    """Whether :func:`conv_weight_grad_taps` beats XLA:CPU's weight-gradient convolution for a 3x3
    ``ci -> co`` convolution (measured at the TRN's and the refinement's training shapes, 2 cores).

    Many channels: 96 -> 96 at 2x72x96 52 vs 77 ms, 256 -> 126 at 72x96 56 vs 129 ms. Output widths
    that are not a multiple of 32 are slow in XLA's kernel at any size: 48 -> 48 at 2x144x192 117 vs
    196 ms, 48 -> 24 83 vs 101 ms, 256 -> 2 at 72x96 7.8 vs 57 ms. Few channels with a multiple of
    32 stay with XLA: 64 -> 32 at 2x144x192 84 vs 78 ms, 32 -> 32 58 vs 54 ms.
    """
    return ci * co >= GEMM_WEIGHT_GRAD_MIN_CHANNELS or co % 32 != 0


def conv_weight_grad_taps(x: jax.Array, dy: jax.Array, kernel_hw: tuple, *, precision=None) -> jax.Array:
    """Weight gradient of a stride-1 convolution with symmetric 'same' zero padding, one GEMM per tap.

    ``dW[i, j] = sum_{n,h,w} xpad[n, h + i, w + j]^T dy[n, h, w]``. Rows of the padded input are
    flattened with the output laid on the same "wide" grid (``W + kw - 1`` columns, the extra ones zero
    in ``dy``), so each tap is ``x^T (Ci, N*U) @ shift(dy) (N*U, Co)`` with a contiguous shifted copy of
    ``dy``: GEMMs in the layout XLA:CPU runs fastest. Sums in another order than the convolution's.

    Args:
      x: ``(N, H, W, Ci)``; dy: ``(N, H, W, Co)``; kernel_hw: odd ``(kh, kw)``.
      precision: of the dots (``lax.Precision`` or None).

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


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _conv_same_taps_grad(x, w, precision):
    return _conv_same(x, w, precision)


def _conv_same(x, w, precision):
    kh, kw = w.shape[:2]
    return jax.lax.conv_general_dilated(x, w, (1, 1), ((kh // 2, kh // 2), (kw // 2, kw // 2)),
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=precision)


def _conv_same_fwd(x, w, precision):
    return _conv_same(x, w, precision), (x, w)


def _conv_same_bwd(precision, res, g):
    x, w = res
    dx = jax.vjp(lambda x_: _conv_same(x_, w, precision), x)[1](g)[0]
    dw = conv_weight_grad_taps(x, g, w.shape[:2], precision=precision).astype(w.dtype)
    return dx, dw


_conv_same_taps_grad.defvjp(_conv_same_fwd, _conv_same_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv_native_grad(x, w, strides, padding, precision):
    return _conv(x, w, strides, padding, precision)


def _conv(x, w, strides, padding, precision):
    return jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        precision=precision)


def _conv_native_fwd(x, w, strides, padding, precision):
    return _conv(x, w, strides, padding, precision), (x, w)


def _conv_native_bwd(strides, padding, precision, res, g):
    x, w = res
    dx = jax.vjp(lambda x_: _conv(x_, w, strides, padding, precision), x)[1](g)[0]
    dw = conv_weight_grad_cpu.conv_weight_grad(x, g.astype(x.dtype), w.shape[:2], strides, padding)
    return dx, dw.astype(w.dtype)


_conv_native_grad.defvjp(_conv_native_fwd, _conv_native_bwd)


#: Whether float32 3x3 stride-1 'same' convolutions on CPU run by Winograd's F(2x2, 3x3) where
#: :func:`ematch_jax.winograd.pays` (with the native kernels available).
WINOGRAD = True


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                         dimension_numbers=None, feature_group_count=1, precision=None, **kwargs):
    """``lax.conv_general_dilated`` (the signature ``nnx.Conv`` calls) with faster weight gradients on
    CPU for NHWC convolutions with explicit padding, and float32 3x3 stride-1 'same' convolutions by
    Winograd's F(2x2, 3x3) where :func:`ematch_jax.winograd.pays` (and :data:`WINOGRAD`): their values
    equal the direct convolution's to rounding (as close to the exact sums), the others' are XLA's own.
    Everything else goes to lax.

    - float32 3x3 stride 1 with padding 1, even H and W, enough pixels and channels
      (:func:`ematch_jax.winograd.pays`), with the native kernels available: :func:`ematch_jax.winograd.conv3x3`,
      forward and input gradient (3x3 384 -> 128 at 72x96: 50 -> 31 ms), and its kernel gradient where
      the channels are many (96 x 96 or more, also at 36x48; its 16 products with the native
      :func:`ematch_jax.model.conv_weight_grad_cpu.matmul_tn`), else the native direct one below;
    - other float32 convolutions with symmetric padding, where :func:`ematch_jax.model.conv_weight_grad_cpu.available`
      (x86-64 with AVX-512 or AVX2 + FMA): the native kernel, any kernel size and stride (3x3 64 -> 32 at 2x144x192:
      69 -> 10.9 ms; 384 -> 256 at 72x96: 94 ms with the per-tap GEMMs -> 69 ms; the 1x1 convolutions
      too: the paper model's flow train step 7.17 -> 6.86 s; those of stride 1 with
      :func:`ematch_jax.model.conv_weight_grad_cpu.matmul_tn`, see :func:`dot_general`);
    - otherwise, stride 1 with 'same' padding and odd kernels larger than 1x1 where
      :func:`taps_weight_grad_pays`:
      :func:`conv_weight_grad_taps` (3x3 384 -> 128 at 72x96: 129 -> 70 ms; 256 -> 192: 150 -> 66 ms;
      96 -> 48 at 2x72x96: 54 -> 16 ms).
    """
    kh, kw, ci, co = (rhs.shape if rhs.ndim == 4 else (0, 0, 0, 0))
    nhwc = rhs.ndim == 4 and dimension_numbers == jax.lax.conv_dimension_numbers(
        lhs.shape, rhs.shape, ("NHWC", "HWIO", "NHWC"))
    explicit = not isinstance(padding, str)
    pads = tuple(tuple(int(q) for q in p) for p in padding) if explicit else ()
    plain = (
        nhwc and not kwargs.get("preferred_element_type") and kwargs.get("out_sharding") is None
        and feature_group_count == 1 and explicit
        and tuple(lhs_dilation or (1, 1)) == (1, 1) and tuple(rhs_dilation or (1, 1)) == (1, 1)
        and jax.default_backend() == "cpu")
    strides = tuple(int(s) for s in window_strides)
    taps = (plain and kh * kw > 1 and strides == (1, 1) and kh % 2 == 1 and kw % 2 == 1
            and taps_weight_grad_pays(ci, co) and pads == ((kh // 2, kh // 2), (kw // 2, kw // 2)))
    native_f32 = (plain and lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32
                  and conv_weight_grad_cpu.available())
    if (native_f32 and WINOGRAD and strides == (1, 1) and pads == ((1, 1), (1, 1))
            and winograd.supports(lhs.shape, rhs.shape, lhs.dtype)):
        forward_pays, weight_grad_pays = winograd.pays(lhs.shape, rhs.shape)
        if forward_pays or weight_grad_pays:
            return winograd.conv3x3(lhs, rhs, precision, forward_pays, weight_grad_pays)
    if native_f32 and all(a == b for a, b in pads):
        return _conv_native_grad(lhs, rhs, strides, pads, precision)
    if taps:
        return _conv_same_taps_grad(lhs, rhs, precision)
    return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
                                        rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
                                        feature_group_count=feature_group_count, precision=precision,
                                        **kwargs)


#: Whether the input gradient ``dy @ w.T`` of the float32 NHWC dense layers of :func:`dot_general` is
#: the native kernel (``ematch_jax/native/dense.cc``) rather than XLA's dot (their weight gradient is the
#: native 1x1 kernel either way; their forward product stays XLA's, which fuses it with its neighbours).
NATIVE_DENSE_GRAD = True
DENSE_TARGET = "ematch_jax_dense_f32"


def dense_native(x: jax.Array, w: jax.Array, *, transpose: bool = False) -> jax.Array:
    """``x (N, Ci) @ w (Ci, Co)`` -> ``(N, Co)`` float32 with the native kernel; with ``transpose``,
    ``x @ w.T`` for ``w (Co, Ci)`` (an input gradient, without transposing ``w`` in XLA). CPU only;
    needs :func:`ematch_jax.native.available`.

    Why: the input gradients of the attention's projections and FFN in training. With it the paper
    model's flow train step at 288x384 went 8.10 -> 7.65 s and 7.57 -> 7.08 s (medians of 8 and 6
    interleaved rounds, in two sessions of one hour), although alone, on a fast hour, it is only
    0.74-1.7x XLA's dot (``python experiments/bench_dense.py``: 1.63 vs 2.21 ms for 13824 x 128 -> 128,
    0.82 vs 0.48 ms for 3456 x 128 -> 128); inside the step XLA's dots for ``dy @ w.T`` run slower than
    alone. Running the forward products through it too gained nothing more (5.79 vs 5.85 s) and nothing
    for inference (7.19 vs 7.28 s), where XLA fuses the dots with their neighbours.
    """
    co = w.shape[0] if transpose else w.shape[1]
    call = jax.ffi.ffi_call(DENSE_TARGET, jax.ShapeDtypeStruct((x.shape[0], co), jnp.float32),
                            vmap_method="sequential")
    return call(x, w, transpose=bool(transpose), threads=np.int64(conv_weight_grad_cpu.THREADS))


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def _dense_native_grad(x, w, precision):
    return _dense(x, w, precision)


def _dense(x, w, precision):
    return jax.lax.dot_general(x, w, (((x.ndim - 1,), (0,)), ((), ())), precision=precision)


def _dense_native_fwd(x, w, precision):
    return _dense(x, w, precision), (x, w)


def _dense_native_bwd(precision, res, g):
    x, w = res
    g = g.astype(x.dtype)
    if NATIVE_DENSE_GRAD:
        dx = dense_native(g.reshape(-1, g.shape[-1]), w, transpose=True).reshape(x.shape)
    else:
        dx = jax.vjp(lambda x_: _dense(x_, w, precision), x)[1](g)[0]
    dw = conv_weight_grad_cpu.conv_weight_grad(x, g, (1, 1), (1, 1), ((0, 0), (0, 0)))
    return dx, dw[0, 0].astype(w.dtype)


_dense_native_grad.defvjp(_dense_native_fwd, _dense_native_bwd)


def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kwargs):
    """``lax.dot_general`` (the signature ``nnx.Linear`` calls) which, for a float32 NHWC
    ``lhs (N, H, W, Ci)`` times ``rhs (Ci, Co)`` on CPU, runs its derivatives with the native kernels:
    the input gradient with :func:`dense_native` (where :data:`NATIVE_DENSE_GRAD`), the weight gradient with
    :mod:`conv_weight_grad_cpu` as a 1x1 convolution (its :func:`~conv_weight_grad_cpu.matmul_tn`). XLA:CPU
    otherwise transposes both operands for ``x^T dy`` (the attention's projections and FFN at 2x72x96: one
    7 MB copy each) and runs 128 -> 128 at 83 GFLOP/s (native: 220-270 on an AVX-512 machine). On the
    2-core AVX2 machine matmul_tn against the convolution kernel's 1x1 case (``/tmp`` harness, 7 interleaved
    rounds, 2026-12-17): 256 -> 1024 at 2x72x96 64.2 -> 51.7 ms, 1024 -> 128 51.6 -> 42.0 ms, 128 -> 128
    6.3 -> 4.7 ms; with the Winograd kernel gradients' products on it too, the flow train step went
    8.99-9.14 -> 8.63-8.73 s (one process, 4 interleaved rounds). Everything else goes to lax.
    """
    dims = tuple(tuple(tuple(int(i) for i in axes) for axes in pair) for pair in dimension_numbers)
    if (lhs.ndim == 4 and rhs.ndim == 2 and dims == (((3,), (0,)), ((), ()))
            and preferred_element_type is None and kwargs.get("out_sharding") is None
            and lhs.dtype == jnp.float32 and rhs.dtype == jnp.float32 and jax.default_backend() == "cpu"
            and conv_weight_grad_cpu.available()):
        return _dense_native_grad(lhs, rhs, precision)
    return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                               preferred_element_type=preferred_element_type, **kwargs)


def conv(in_ch: int, out_ch: int, kernel: int, *, stride: int = 1, padding: int | None = None,
         bias: bool = True, dtype=jnp.float32, kernel_init=None, rngs: nnx.Rngs) -> nnx.Conv:
    """A 2-D convolution as PyTorch's ``nn.Conv2d(in_ch, out_ch, kernel, stride, padding)``.

    ``padding`` defaults to ``kernel // 2`` (symmetric, zeros). Input ``(B, H, W, in_ch)`` ->
    ``(B, floor((H + 2p - k) / s) + 1, ..., out_ch)``.
    """
    p = kernel // 2 if padding is None else padding
    return nnx.Conv(
        in_ch, out_ch, (kernel, kernel), strides=(stride, stride), padding=((p, p), (p, p)),
        use_bias=bias, dtype=dtype, param_dtype=jnp.float32,
        kernel_init=kernel_init or torch_default_kernel_init(),
        bias_init=torch_default_bias_init(in_ch * kernel * kernel),
        conv_general_dilated=conv_general_dilated, rngs=rngs)


def conv_padded_inputs(layer: nnx.Conv, x: jax.Array, multiple: int = 4) -> jax.Array:
    """``layer(x)`` with the input channels (of ``x`` and of the kernel) zero-padded to a multiple
    of ``multiple``: the same sums, in the same order, plus zeros.

    XLA:CPU's YNNPACK convolutions are slow on 3 or 15 input channels: the TRN's 7x7 stride-2 stem
    on ``(2, 480, 640, 3)`` takes 318 ms, and 23 ms with 4 channels (15 -> 16: 136 -> 52 ms).

    Args:
      layer: an ``nnx.Conv`` (NHWC, HWIO kernel), as made by :func:`conv`.
      x: ``(B, H, W, layer.in_features)``.

    Returns:
      ``(B, H', W', layer.out_features)`` as ``layer(x)``.
    """
    pad = -x.shape[-1] % multiple
    if pad == 0 or not isinstance(layer.padding, (tuple, list)):
        return layer(x)
    dtype = layer.dtype or x.dtype
    kernel = jnp.pad(jnp.asarray(layer.kernel[...], dtype), ((0, 0), (0, 0), (0, pad), (0, 0)))
    x = jnp.pad(x.astype(dtype), ((0, 0), (0, 0), (0, 0), (0, pad)))
    y = conv_general_dilated(
        x, kernel, tuple(layer.strides), tuple(tuple(p) for p in layer.padding),
        dimension_numbers=jax.lax.conv_dimension_numbers(x.shape, kernel.shape, ("NHWC", "HWIO", "NHWC")),
        precision=layer.precision)
    if layer.use_bias:
        y = y + jnp.asarray(layer.bias[...], dtype)
    return y


def conv_shared_input(layers, x: jax.Array) -> list:
    """``[layer(x) for layer in layers]`` as one convolution with the kernels (and biases)
    concatenated along the output channels; the layers must share kernel size, strides, padding,
    input width, ``use_bias``, dtype and precision.

    Each output channel is the same sum as in its own convolution (values equal up to the
    kernel's summation order). XLA:CPU runs the wider convolution faster: the TRN's ConvGRU ``z``
    and ``r`` convs (2x240x320, 48 -> 2x24) take 49 ms instead of 66 ms, (2x120x160, 96 -> 2x48)
    39 instead of 50 ms.
    """
    first = layers[0]
    for other in layers[1:]:
        same = (other.kernel_size == first.kernel_size and other.strides == first.strides
                and other.padding == first.padding and other.in_features == first.in_features
                and other.use_bias == first.use_bias and other.dtype == first.dtype
                and other.precision == first.precision)
        if not same:
            raise ValueError("conv_shared_input needs convolutions of the same geometry")
    dtype = first.dtype or x.dtype
    kernel = jnp.concatenate([jnp.asarray(layer.kernel[...], dtype) for layer in layers], axis=-1)
    padding = first.padding
    if not isinstance(padding, str):
        padding = tuple(tuple(p) for p in padding)
    x = x.astype(dtype)
    y = conv_general_dilated(
        x, kernel, tuple(first.strides), padding,
        dimension_numbers=jax.lax.conv_dimension_numbers(x.shape, kernel.shape, ("NHWC", "HWIO", "NHWC")),
        precision=first.precision)
    if first.use_bias:
        y = y + jnp.concatenate([jnp.asarray(layer.bias[...], dtype) for layer in layers])
    splits = np.cumsum([layer.out_features for layer in layers])[:-1]
    return jnp.split(y, splits, axis=-1)


def instance_norm(x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """``nn.InstanceNorm2d`` without affine parameters: per sample and channel over H, W.

    ``x (B, H, W, C)`` -> same shape and dtype; statistics in at least float32 (biased variance).
    """
    xf = x.astype(jnp.promote_types(x.dtype, jnp.float32))
    mean = jnp.mean(xf, axis=(1, 2), keepdims=True)
    var = jnp.mean(jnp.square(xf - mean), axis=(1, 2), keepdims=True)
    return ((xf - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)


class ConvGRU(nnx.Module):
    """Convolutional GRU cell (3x3 convs with biases).

    ``h (B, H, W, hidden)``, ``x (B, H, W, input)`` -> ``h' (B, H, W, hidden)``:
    ``z = sigmoid(convz[h, x])``, ``r = sigmoid(convr[h, x])``, ``q = tanh(convq[r h, x])``,
    ``h' = (1 - z) h + z q``.
    """

    def __init__(self, hidden: int, input_dim: int, *, kernel: int = 3, dtype=jnp.float32,
                 kernel_init=None, rngs: nnx.Rngs):
        c = hidden + input_dim
        self.convz = conv(c, hidden, kernel, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        self.convr = conv(c, hidden, kernel, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        self.convq = conv(c, hidden, kernel, dtype=dtype, kernel_init=kernel_init, rngs=rngs)

    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        hx = jnp.concatenate([h, x], axis=-1)
        z, r = (jax.nn.sigmoid(t) for t in conv_shared_input((self.convz, self.convr), hx))
        q = jnp.tanh(self.convq(jnp.concatenate([r * h, x], axis=-1)))
        return (1 - z) * h + z * q


class Shortcut(nnx.Module):
    """Projection shortcut of a residual block: ``IN(conv1x1 stride s, with bias)``."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, dtype, kernel_init, rngs):
        self.conv = conv(in_ch, out_ch, 1, stride=stride, padding=0, dtype=dtype,
                         kernel_init=kernel_init, rngs=rngs)

    def __call__(self, x):
        return instance_norm(self.conv(x))


class ResidualBlock(nnx.Module):
    """``relu(shortcut(x) + relu(IN(conv3x3(relu(IN(conv3x3_s(x)))))))``, convs without bias.

    ``x (B, H, W, in_ch)`` -> ``(B, H/s, W/s, out_ch)``; identity shortcut when ``s == 1`` and
    ``in_ch == out_ch``.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, *, dtype=jnp.float32,
                 kernel_init=None, rngs: nnx.Rngs):
        self.conv1 = conv(in_ch, out_ch, 3, stride=stride, bias=False, dtype=dtype,
                          kernel_init=kernel_init, rngs=rngs)
        self.conv2 = conv(out_ch, out_ch, 3, bias=False, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        if stride != 1 or in_ch != out_ch:
            self.downsample = Shortcut(in_ch, out_ch, stride, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        else:
            self.downsample = None

    def __call__(self, x):
        y = jax.nn.relu(instance_norm(self.conv1(x)))
        y = jax.nn.relu(instance_norm(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return jax.nn.relu(x + y)


def call_pure(modules, fn, *, remat: bool = False):
    """Wrap ``fn(modules, *args)`` into a pure function of ``*args`` (for ``lax.scan`` / remat).

    The modules' state is closed over; ``jax.checkpoint`` is applied when ``remat``.
    """
    graphdef, state = nnx.split(modules)

    def pure(*args):
        return fn(nnx.merge(graphdef, state), *args)

    return jax.checkpoint(pure) if remat else pure
