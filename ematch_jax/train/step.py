"""The train step: one pure function ``(state, batch, rng) -> (state, metrics)``, jitted with donated state.

:func:`make_train_step` builds it for a sequence of *updates*: ``('flow',)``, ``('disparity',)`` or
``('flow', 'disparity')`` (unified: the release's alternation, one flow batch then one disparity batch,
each its own optimiser update through the one shared optimiser). For a single update ``batch`` is
the loader's batch dict (``v0``, ``v1`` ``(B, H, W, bins)``, ``valid (B, H, W)``, ``flow (B, H, W, 2)``
or ``disparity (B, H, W)``); for several it is ``{task: batch}``.

Per update: forward in train mode (``(N, B, H, W, 2)`` / ``(N, B, H, W)`` predictions), the task's loss
in float32 (whatever the model's compute dtype), gradients, global-norm clipping, AdamW. Parameters
that only the *other* task uses (its head: the model's ``head_modules(task)``, for EMatch
``refine_proj_<task>`` and ``refine_<task>``) are frozen during an update, moments and weight decay
included, as PyTorch does for parameters whose gradient is ``None``. An update whose loss or gradient
is not finite is skipped (state unchanged, ``<task>/skipped`` = 1 in the metrics), as the release skips
NaN losses; never a silent NaN.

:func:`jit_train_step` places it on a mesh (see :mod:`ematch_jax.train.sharding`).
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import optax

from ematch_jax.tasks import TASKS
from ematch_jax.train.losses import get_loss, split_loss_output
from ematch_jax.train.state import TrainState



def _path_str(path) -> str:
    parts = []
    for k in path:
        for attr in ("key", "name", "idx"):
            if hasattr(k, attr):
                parts.append(str(getattr(k, attr)))
                break
    return "/".join(parts)


def default_head_modules(task: str) -> tuple[str, ...]:
    """EMatch's naming of ``task``'s head (``refine_proj_<task>``, ``refine_<task>``), for models
    without a ``head_modules`` method."""
    return (f"refine_proj_{task}", f"refine_{task}")


def task_heads(graphdef, params=None) -> dict[str, tuple[str, ...]]:
    """``{task: top-level attribute names of task's own head}`` for every task of ``TASKS``, from the
    model's ``head_modules(task)`` (``graphdef`` may be the module itself; otherwise it is merged with
    ``params``, which may be tracers). Models without the method: :func:`default_head_modules`."""
    from flax import nnx

    model = graphdef
    if isinstance(graphdef, nnx.GraphDef):
        model = nnx.merge(graphdef, params) if params is not None else None
    fn = getattr(model, "head_modules", None)
    return {t: tuple(fn(t)) if fn is not None else default_head_modules(t) for t in TASKS}


def frozen_mask(params, task: str, heads: Mapping[str, Sequence[str]] | None = None):
    """Tree of Python bools like ``params``: True where a parameter belongs to another task's head.

    ``heads``: ``{task: top-level names}`` (:func:`task_heads`; default :func:`default_head_modules`).
    """
    heads = heads if heads is not None else {t: default_head_modules(t) for t in TASKS}
    frozen = {name for t, names in heads.items() if t != task for name in names}
    return jax.tree_util.tree_map_with_path(lambda p, _: _path_str(p).split("/")[0] in frozen, params)


def _keep_frozen(new, old, mask, params_def):
    """In an optimiser state, keep ``old`` for every params-shaped subtree's masked leaves."""
    if jax.tree.structure(new) == params_def:
        return jax.tree.map(lambda n, o, m: o if m else n, new, old, mask)
    if isinstance(new, tuple) and not hasattr(new, "shape"):
        parts = [_keep_frozen(n, o, mask, params_def) for n, o in zip(new, old)]
        return type(new)(*parts) if hasattr(new, "_fields") else type(new)(parts)
    return new


def _tree_where(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def make_train_step(
    graphdef,
    tx: optax.GradientTransformation,
    *,
    updates: Sequence[str] = ("flow",),
    losses: dict[str, Any] | None = None,
    gamma: float = 0.8,
    max_value: float = 400.0,
    apply_fn: Callable | None = None,
    schedule: Callable | None = None,
    heads: Mapping[str, Sequence[str]] | None = None,
) -> Callable[[TrainState, dict, jax.Array], tuple[TrainState, dict]]:
    """The pure step. ``losses``: ``{task: name or fn}`` (default: the release's loss per task); a
    loss is ``fn(preds, target, valid, *, gamma, max_value) -> loss`` or ``-> (loss, aux)``.

    ``apply_fn(graphdef, params, v0, v1, *, task, train)`` defaults to ``ematch_jax.model.forward``.
    ``schedule``: the optimiser's learning-rate schedule, only to report ``lr``.
    ``heads``: ``{task: top-level parameter names of its head}`` frozen in the other task's updates
    (default :func:`task_heads` of ``graphdef``: the model's ``head_modules``).
    Metrics: ``<task>/loss``, ``<task>/grad_norm``, ``<task>/skipped``, ``lr`` (the learning rate of
    the step) and ``<task>/<key>`` for each entry of the loss's ``aux`` (the built-in losses: ``epe``,
    ``1px|3px|5px``, ``valid_fraction``).
    """
    updates = tuple(updates)
    if not updates or any(t not in TASKS for t in updates):
        raise ValueError(f"updates must be tasks of {TASKS}, got {updates}")
    if apply_fn is None:
        from ematch_jax.model import forward as apply_fn  # noqa: N813
    losses = losses or {}
    loss_fns = {t: get_loss(losses.get(t), t) for t in updates}

    def one_update(params, opt_state, batch, task):
        def objective(p):
            preds = apply_fn(graphdef, p, batch["v0"], batch["v1"], task=task, train=True)
            preds = preds.astype(jnp.promote_types(preds.dtype, jnp.float32))  # bf16 -> f32; f64 stays
            out = loss_fns[task](preds, batch[task], batch["valid"], gamma=gamma, max_value=max_value)
            return split_loss_output(out)

        (loss, aux), grads = jax.value_and_grad(objective, has_aux=True)(params)
        gnorm = optax.tree.norm(grads)
        new_updates, new_opt = tx.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, new_updates)
        mask = frozen_mask(params, task, heads if heads is not None else task_heads(graphdef, params))
        if any(jax.tree.leaves(mask)):
            pdef = jax.tree.structure(params)
            new_params = jax.tree.map(lambda n, o, m: o if m else n, new_params, params, mask)
            new_opt = _keep_frozen(new_opt, opt_state, mask, pdef)
        ok = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        new_params = _tree_where(ok, new_params, params)
        new_opt = _tree_where(ok, new_opt, opt_state)
        metrics = {f"{task}/loss": loss, f"{task}/grad_norm": gnorm, f"{task}/skipped": (~ok).astype(jnp.float32)}
        metrics.update({f"{task}/{k}": v for k, v in aux.items()})
        return new_params, new_opt, metrics

    single = len(updates) == 1

    def step(state: TrainState, batch: dict, rng: jax.Array | None = None):
        """(state, batch, rng) -> (state, metrics); ``rng`` defaults to ``fold_in(state.rng, step)``."""
        del rng  # the network is deterministic; the key is kept for stochastic extensions
        params, opt_state = state.params, state.opt_state
        metrics: dict[str, jax.Array] = {}
        lr = None
        for task in updates:
            b = batch if single else batch[task]
            count = _adam_count(opt_state)
            params, opt_state, m = one_update(params, opt_state, b, task)
            metrics.update(m)
            if lr is None and schedule is not None and count is not None:
                lr = schedule(count)
        if lr is not None:
            metrics["lr"] = jnp.asarray(lr, jnp.float32)
        new_state = TrainState(step=state.step + 1, params=params, opt_state=opt_state, rng=state.rng)
        return new_state, metrics

    step.updates = updates  # type: ignore[attr-defined]
    step.tx = tx  # type: ignore[attr-defined]
    return step


def _adam_count(opt_state):
    """The update counter of the first ScaleByAdamState found (None if none)."""
    found = []

    def visit(x):
        if isinstance(x, optax.ScaleByAdamState):
            found.append(x.count)
        elif isinstance(x, tuple) and not hasattr(x, "shape"):
            for y in x:
                visit(y)

    visit(opt_state)
    return found[0] if found else None


def jit_train_step(step: Callable, mesh, state: TrainState, *, rule: str = "replicated"):
    """``jax.jit`` of ``step`` with the state donated, the batch sharded on ``'data'``, params per ``rule``.

    Returns ``(jitted, state_shardings)``; put the state with ``jax.device_put(state, state_shardings)``
    and batches with :func:`ematch_jax.train.sharding.put_batch`.
    """
    from ematch_jax.train.sharding import batch_sharding, replicated, tree_shardings

    state_sh = tree_shardings(mesh, state, rule)

    @functools.wraps(step)
    def on_mesh(*args):
        # the mesh is visible while tracing: batch-local kernels (``cpu_ops``) then run per device shard
        with jax.sharding.use_abstract_mesh(mesh.abstract_mesh):
            return step(*args)

    jitted = jax.jit(
        on_mesh,
        in_shardings=(state_sh, batch_sharding(mesh), replicated(mesh)),
        out_shardings=(state_sh, replicated(mesh)),
        donate_argnums=(0,),
    )
    return jitted, state_sh
