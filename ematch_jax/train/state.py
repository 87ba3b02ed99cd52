"""The training state: one pytree holding everything a resumed run needs.

``TrainState(step, params, opt_state, rng)``:

- ``step``: int32 scalar, completed training steps (a unified step = one flow + one disparity update);
  the data order is a deterministic function of it (``Loader.batch(step)``), so it is all a resume
  needs to continue the same data stream.
- ``params``: the model's ``nnx.Param`` state (``nnx.split(model)[1]``).
- ``opt_state``: optax state of :func:`ematch_jax.train.optim.make_optimizer`.
- ``rng``: a raw ``uint32[2]`` PRNG key (raw, not a typed key, so Orbax stores it as a plain array);
  the step function folds the step into it, so a resumed run draws the same numbers.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import optax


@jax.tree_util.register_dataclass
@dataclasses.dataclass
class TrainState:
    step: jax.Array
    params: Any
    opt_state: Any
    rng: jax.Array

    @classmethod
    def create(cls, params, tx: optax.GradientTransformation, seed: int = 0) -> "TrainState":
        return cls(
            step=jnp.zeros((), jnp.int32),
            params=params,
            opt_state=tx.init(params),
            rng=jax.random.PRNGKey(seed),
        )


def abstract(state: TrainState) -> TrainState:
    """The same tree of ``jax.ShapeDtypeStruct`` (with shardings): the target of an Orbax restore."""
    import orbax.checkpoint as ocp

    return jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
