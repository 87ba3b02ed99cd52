"""Refinement: the RAFT-style motion encoder, the ConvGRU update block with its displacement
head, the context projection, and the convex-upsampling mask predictor. NHWC throughout.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import nnx

from ematch_jax.model.layers import ConvGRU, conv


class MotionEncoder(nnx.Module):
    """``(flow (B,H,W,D), corr (B,H,W,Cc)) -> (B,H,W,out)``:
    ``relu(convc2(relu(convc1 corr)))``, ``relu(convf2(relu(convf1 flow)))`` (7x7 then 3x3),
    ``relu(conv3x3(cat)) -> out - D`` channels, then ``cat[that, flow]``."""

    def __init__(self, corr_ch: int, flow_ch: int, channels: tuple = (256, 192, 128, 64, 128), *,
                 ops, dtype=jnp.float32, rngs: nnx.Rngs):
        c1, c2, f1, f2, out = channels
        kw = dict(ops=ops, dtype=dtype, rngs=rngs)
        self.convc1 = conv(corr_ch, c1, 1, padding=0, **kw)
        self.convc2 = conv(c1, c2, 3, **kw)
        self.convf1 = conv(flow_ch, f1, 7, **kw)
        self.convf2 = conv(f1, f2, 3, **kw)
        self.conv = conv(c2 + f2, out - flow_ch, 3, **kw)

    def __call__(self, flow, corr):
        cor = jax.nn.relu(self.convc2(jax.nn.relu(self.convc1(corr))))
        flo = jax.nn.relu(self.convf2(jax.nn.relu(self.convf1(flow))))
        out = jax.nn.relu(self.conv(jnp.concatenate([cor, flo], axis=-1)))
        return jnp.concatenate([out, flow.astype(out.dtype)], axis=-1)


class FlowHead(nnx.Module):
    """``conv3x3(relu(conv3x3(x, in -> mid)), mid -> D)``: ``(B,H,W,in) -> (B,H,W,D)``."""

    def __init__(self, in_ch: int, mid: int, out_ch: int, *, ops, dtype=jnp.float32, rngs: nnx.Rngs):
        self.conv1 = conv(in_ch, mid, 3, ops=ops, dtype=dtype, rngs=rngs)
        self.conv2 = conv(mid, out_ch, 3, ops=ops, dtype=dtype, rngs=rngs)

    def __call__(self, x):
        return self.conv2(jax.nn.relu(self.conv1(x)))


class UpdateBlock(nnx.Module):
    """One refinement step (module ``refine_{task}``):
    ``(net (B,H,W,hidden), inp (B,H,W,context), corr (B,H,W,Cc), flow (B,H,W,D))`` ->
    ``(net', delta (B,H,W,D))`` with ``net' = GRU(net, cat[inp, motion(flow, corr)])``."""

    def __init__(self, corr_ch: int, flow_ch: int, *, hidden: int = 128, context: int = 128,
                 motion_channels: tuple = (256, 192, 128, 64, 128), ops, dtype=jnp.float32, rngs: nnx.Rngs):
        kw = dict(ops=ops, dtype=dtype, rngs=rngs)
        self.encoder = MotionEncoder(corr_ch, flow_ch, motion_channels, **kw)
        self.gru = ConvGRU(hidden, context + motion_channels[4], **kw)
        self.flow_head = FlowHead(hidden, 2 * hidden, flow_ch, **kw)

    def __call__(self, net, inp, corr, flow):
        motion = self.encoder(flow, corr)
        net = self.gru(net, jnp.concatenate([inp, motion], axis=-1))
        return net, self.flow_head(net)


class ContextProjection(nnx.Module):
    """``refine_proj_{task}``: ``feat0 (B,H,W,C) -> (net = tanh, inp = relu)``, split of a 1x1 conv."""

    def __init__(self, in_ch: int, hidden: int, context: int, *, ops, dtype=jnp.float32, rngs: nnx.Rngs):
        self.hidden = hidden
        self.conv = conv(in_ch, hidden + context, 1, padding=0, ops=ops, dtype=dtype, rngs=rngs)

    def __call__(self, feat):
        proj = self.conv(feat)
        return jnp.tanh(proj[..., :self.hidden]), jax.nn.relu(proj[..., self.hidden:])


class Upsampler(nnx.Module):
    """Convex-upsampling mask (module ``upsampler``):
    ``conv1x1(relu(conv3x3(cat[flow2, feat0], 2+C -> mid)), mid -> 9 f^2)``, ``(B,H,W,2+C) -> (B,H,W,9 f^2)``."""

    def __init__(self, in_ch: int, mid: int, factor: int, *, ops, dtype=jnp.float32, rngs: nnx.Rngs):
        self.conv1 = conv(in_ch, mid, 3, ops=ops, dtype=dtype, rngs=rngs)
        self.conv2 = conv(mid, factor * factor * 9, 1, padding=0, ops=ops, dtype=dtype, rngs=rngs)

    def __call__(self, x):
        return self.conv2(jax.nn.relu(self.conv1(x)))
