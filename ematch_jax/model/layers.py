"""Small building blocks shared by the EMatch modules: convolutions with the release's
initialisers, parameter-free instance norm, the convolutional GRU cell and the residual block.

All tensors NHWC. Convolution kernels are HWIO (``nnx.Conv``), biases ``(O,)``. Every convolution runs
the model's ``ops.conv`` (:class:`~ematch_jax.model.ops.Ops`).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx



def _fans(shape) -> tuple[int, int]:
    """``(fan_in, fan_out)`` of an HWIO conv kernel or an ``(in, out)`` linear kernel."""
    rf = int(np.prod(shape[:-2])) if len(shape) > 2 else 1
    return shape[-2] * rf, shape[-1] * rf


def _host_draw(key, shape, dtype, sample):
    """``sample(rng, shape)`` drawn by a NumPy generator seeded from ``key``'s data, as a ``dtype`` array.

    The same values whether ``key`` is concrete (eager build: no XLA program per parameter shape) or traced
    (a build under ``jax.jit`` / ``nnx.jit``: the draw runs on the host through ``jax.pure_callback``).
    """
    shape, dtype = tuple(shape), jnp.dtype(dtype)

    def host(data):
        rng = np.random.default_rng(np.asarray(data).ravel().astype(np.uint64).tolist())
        return np.asarray(sample(rng, shape), dtype)

    data = jax.random.key_data(key)
    if isinstance(data, jax.core.Tracer):
        return jax.pure_callback(host, jax.ShapeDtypeStruct(shape, dtype), data)
    return jnp.asarray(host(data))


def scaled_init(scale: float, mode: str, distribution: str):
    """Variance-scaling initialiser (``var = scale / fan``), ``'uniform'`` or untruncated ``'normal'``,
    drawn on the host (:func:`_host_draw`): deterministic for a given key, eagerly and under jit alike."""

    def init(key, shape, dtype=jnp.float32):
        fan_in, fan_out = _fans(tuple(shape))
        fan = {"fan_in": fan_in, "fan_out": fan_out, "fan_avg": (fan_in + fan_out) / 2}[mode]
        var = scale / max(fan, 1)
        if distribution == "uniform":
            bound = float(np.sqrt(3 * var))
            return _host_draw(key, shape, dtype, lambda rng, s: rng.uniform(-bound, bound, s))
        std = float(np.sqrt(var))
        return _host_draw(key, shape, dtype, lambda rng, s: rng.normal(0.0, std, s))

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
        return _host_draw(key, shape, dtype, lambda rng, s: rng.uniform(-bound, bound, s))

    return init


def conv(in_ch: int, out_ch: int, kernel: int, *, stride: int = 1, padding: int | None = None,
         bias: bool = True, ops, dtype=jnp.float32, kernel_init=None, rngs: nnx.Rngs) -> nnx.Conv:
    """A 2-D convolution as PyTorch's ``nn.Conv2d(in_ch, out_ch, kernel, stride, padding)``, run by ``ops.conv``.

    ``padding`` defaults to ``kernel // 2`` (symmetric, zeros). Input ``(B, H, W, in_ch)`` ->
    ``(B, floor((H + 2p - k) / s) + 1, ..., out_ch)``.
    """
    p = kernel // 2 if padding is None else padding
    return nnx.Conv(
        in_ch, out_ch, (kernel, kernel), strides=(stride, stride), padding=((p, p), (p, p)),
        use_bias=bias, dtype=dtype, param_dtype=jnp.float32,
        kernel_init=kernel_init or torch_default_kernel_init(),
        bias_init=torch_default_bias_init(in_ch * kernel * kernel),
        conv_general_dilated=ops.conv, rngs=rngs)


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

    def __init__(self, hidden: int, input_dim: int, *, kernel: int = 3, ops, dtype=jnp.float32,
                 kernel_init=None, rngs: nnx.Rngs):
        c = hidden + input_dim
        self.ops = ops
        kw = dict(ops=ops, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        self.convz = conv(c, hidden, kernel, **kw)
        self.convr = conv(c, hidden, kernel, **kw)
        self.convq = conv(c, hidden, kernel, **kw)

    def __call__(self, h: jax.Array, x: jax.Array) -> jax.Array:
        hx = jnp.concatenate([h, x], axis=-1)
        z, r = (jax.nn.sigmoid(t) for t in self.ops.conv_shared_input((self.convz, self.convr), hx))
        q = jnp.tanh(self.convq(jnp.concatenate([r * h, x], axis=-1)))
        return (1 - z) * h + z * q


class Shortcut(nnx.Module):
    """Projection shortcut of a residual block: ``IN(conv1x1 stride s, with bias)``."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, *, ops, dtype, kernel_init, rngs):
        self.conv = conv(in_ch, out_ch, 1, stride=stride, padding=0, ops=ops, dtype=dtype,
                         kernel_init=kernel_init, rngs=rngs)

    def __call__(self, x):
        return instance_norm(self.conv(x))


class ResidualBlock(nnx.Module):
    """``relu(shortcut(x) + relu(IN(conv3x3(relu(IN(conv3x3_s(x)))))))``, convs without bias.

    ``x (B, H, W, in_ch)`` -> ``(B, H/s, W/s, out_ch)``; identity shortcut when ``s == 1`` and
    ``in_ch == out_ch``.
    """

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, *, ops, dtype=jnp.float32,
                 kernel_init=None, rngs: nnx.Rngs):
        kw = dict(ops=ops, dtype=dtype, kernel_init=kernel_init, rngs=rngs)
        self.conv1 = conv(in_ch, out_ch, 3, stride=stride, bias=False, **kw)
        self.conv2 = conv(out_ch, out_ch, 3, bias=False, **kw)
        if stride != 1 or in_ch != out_ch:
            self.downsample = Shortcut(in_ch, out_ch, stride, **kw)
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
