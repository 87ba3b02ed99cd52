"""A tiny stand-in for EMatch with the same call signature (fast to compile), for train-step tests.

``StandIn(rngs)``: a shared conv encoder and per-task heads named like the real ones
(``refine_proj_<task>``, ``refine_<task>``); ``forward(graphdef, params, v0, v1, *, task, train)`` returns
``(2, B, H, W, 2)`` / ``(2, B, H, W)`` in train mode, the last of them otherwise.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import nnx


class StandIn(nnx.Module):
    def __init__(self, bins: int = 15, *, rngs: nnx.Rngs, tasks=("flow", "disparity")):
        self.backbone = nnx.Conv(2 * bins, 8, (3, 3), rngs=rngs)
        for task in tasks:
            d = 2 if task == "flow" else 1
            setattr(self, f"refine_proj_{task}", nnx.Conv(8, 8, (1, 1), rngs=rngs))
            setattr(self, f"refine_{task}", nnx.Conv(8, d, (3, 3), rngs=rngs))

    def __call__(self, v0, v1, *, task="flow", train=False):
        x = jnp.tanh(self.backbone(jnp.concatenate([v0, v1], axis=-1)))
        first = getattr(self, f"refine_{task}")(x)
        second = first + getattr(self, f"refine_{task}")(jnp.tanh(getattr(self, f"refine_proj_{task}")(x)))
        preds = jnp.stack([first, second])
        if task == "disparity":
            preds = preds[..., 0]
        return preds if train else preds[-1]


def forward(graphdef, params, v0, v1, *, task="flow", train=False):
    return nnx.merge(graphdef, params)(v0, v1, task=task, train=train)
