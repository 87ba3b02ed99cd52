"""Optimiser of the release: AdamW + PyTorch's OneCycleLR (cosine) + global-norm clipping, with optax.

The release (``train_dsec_ematch_*.py``) uses ``torch.optim.AdamW(lr)`` (betas 0.9/0.999, eps 1e-8,
weight decay 0.01, decoupled), ``torch.nn.utils.clip_grad_norm_(params, 1.0)`` and
``OneCycleLR(max_lr, total_steps=steps + 10000 (+20000 unified), pct_start, cycle_momentum=False,
anneal_strategy='cos')`` with PyTorch's defaults ``div_factor=25``, ``final_div_factor=1e4``.
:func:`onecycle_schedule` reproduces PyTorch's formula exactly, including ``pct_start=0`` (stage 2:
no warm-up, the first step already sits on the cosine decay).

In unified training the release steps the scheduler once per *pair* of updates (one flow, one
disparity); ``updates_per_step=2`` gives the same.
"""
from __future__ import annotations

import math
from typing import Callable

import jax.numpy as jnp
import optax


def onecycle_schedule(
    total_steps: int,
    max_lr: float,
    *,
    pct_start: float = 0.01,
    div_factor: float = 25.0,
    final_div_factor: float = 1e4,
    updates_per_step: int = 1,
) -> Callable:
    """PyTorch ``OneCycleLR(anneal_strategy='cos', three_phase=False)`` as an optax schedule.

    ``schedule(count)`` is the learning rate of update number ``count`` (0-based; the scheduler step is
    ``count // updates_per_step``). Phase 1 rises from ``max_lr/div_factor`` to ``max_lr`` over steps
    ``0 .. pct_start*total - 1``, phase 2 falls to ``max_lr/div_factor/final_div_factor`` at step
    ``total - 1``, both by ``end + (start - end)/2 * (1 + cos(pi*pct))``. Steps past the end keep
    following phase 2's formula, as PyTorch's does (it would raise; we never get there).
    """
    if total_steps < 1:
        raise ValueError(f"onecycle_schedule: total_steps must be >= 1, got {total_steps}")
    initial = max_lr / div_factor
    final = initial / final_div_factor
    end1 = float(pct_start * total_steps) - 1.0
    end2 = float(total_steps - 1)

    def cos_anneal(start, end, rem):
        # end + (start - end)/2 (cos(pi pct) + 1) with rem = 1 - pct, written with sin^2/cos^2 weights of
        # pi/2 * rem: no cancellation, so float32 is accurate at both ends of each phase
        q = 0.5 * math.pi * rem
        return start * jnp.sin(q) ** 2 + end * jnp.cos(q) ** 2

    def schedule(count):
        step = (jnp.asarray(count) // updates_per_step).astype(jnp.float32)
        rem1 = (end1 - step) / end1 if end1 > 0 else jnp.ones_like(step)
        rem2 = (end2 - step) / max(end2 - end1, 1e-12)
        lr1 = cos_anneal(initial, max_lr, rem1)
        lr2 = cos_anneal(max_lr, final, rem2)
        return jnp.where(step <= end1, lr1, lr2)

    return schedule


def make_optimizer(
    schedule: Callable | float,
    *,
    weight_decay: float = 0.01,
    grad_clip: float | None = 1.0,
    b1: float = 0.9,
    b2: float = 0.999,
    eps: float = 1e-8,
) -> optax.GradientTransformation:
    """``clip_by_global_norm(grad_clip)`` then AdamW(schedule, weight decay on every parameter).

    optax's AdamW multiplies the decay by the learning rate, like PyTorch's (``p *= 1 - lr*wd``).
    Differences from PyTorch that remain: clipping scales by ``clip/norm`` where PyTorch uses
    ``clip/(norm + 1e-6)``; Adam's bias-correction count is global where PyTorch keeps one per
    parameter (matters only for parameters that skip updates, e.g. the other task's head in unified
    training, and only over the first few thousand steps).
    """
    parts = []
    if grad_clip is not None and grad_clip > 0:
        parts.append(optax.clip_by_global_norm(grad_clip))
    parts.append(optax.adamw(schedule, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay))
    return optax.chain(*parts)


def release_total_steps(steps: int, mode: str) -> int:
    """The release's OneCycle length: ``steps + 10000`` (single task) or ``steps + 20000`` (unified)."""
    return steps + (20_000 if mode == "unified" else 10_000)
