"""jax2onnx plugins for JAX primitives the network uses that the installed jax2onnx does not lower itself.

The ONNX export (:mod:`ematch_jax.io.onnx_export`) converts the network at the level of JAX's ``lax`` primitives
(jax2onnx's ``jax.lax`` and ``jax.core`` plugins). JAX 0.10 made ``lax.stack`` and ``lax.tile`` primitives of their
own (``stack``: ``jnp.stack``, ``jnp.indices``...; ``tile``: ``jnp.tile``); jax2onnx 0.13.0 knows them only
through its ``jax.numpy`` patches, which are set aside there (jax2onnx 0.17 lowers them with those patches'
plugins). The two plugins here lower them to ONNX:

- ``stack[axis]``: ``Unsqueeze(axis)`` of each operand, then ``Concat(axis)``;
- ``tile[reps]``: ``Tile(reps)`` (JAX's ``reps`` has one entry per dimension, as ONNX's ``repeats``).

:func:`lax_plugins` gives them as ``{primitive name: plugin}``; they are placed into jax2onnx's registry only
while one of our conversions runs, so nothing else converted in the process sees them.
"""
from __future__ import annotations

import functools

__all__ = ["lax_plugins"]


@functools.lru_cache(maxsize=None)
def lax_plugins() -> dict:
    """``{primitive name: jax2onnx PrimitiveLeafPlugin instance}`` of the plugins here (imports jax2onnx; the
    same instances on every call)."""
    import numpy as np
    import onnx_ir as ir
    from jax2onnx.plugins._ir_shapes import _ensure_value_metadata, _stamp_type_and_shape
    from jax2onnx.plugins.plugin_system import PrimitiveLeafPlugin

    def output_name(ctx, out_var, hint):
        spec = ctx.get_value_for_var(out_var, name_hint=ctx.fresh_name(hint))
        name = getattr(spec, "name", None) or ctx.fresh_name(hint)
        producer = getattr(spec, "producer", lambda: None)
        if callable(producer) and producer() is not None:  # taken: a fresh one
            name = ctx.fresh_name(hint)
        return name

    def finish(ctx, value, out_var, dtype):
        if dtype is not None:
            value.type = ir.TensorType(dtype)
        _stamp_type_and_shape(value, tuple(int(d) for d in out_var.aval.shape))
        _ensure_value_metadata(ctx, value)
        ctx.bind_value_for_var(out_var, value)

    def dtype_of(value):
        return getattr(getattr(value, "type", None), "dtype", None)

    class StackPlugin(PrimitiveLeafPlugin):
        """``lax.stack_p`` (``stack[axis]``) -> ``Unsqueeze`` each operand at ``axis``, ``Concat`` along it."""

        def lower(self, ctx, eqn) -> None:
            (out_var,) = eqn.outvars
            rank = len(out_var.aval.shape)
            axis = int(eqn.params.get("axis", 0))
            axis = axis + rank if axis < 0 else axis
            if not 0 <= axis < rank:
                raise ValueError(f"stack: axis {eqn.params.get('axis')} out of range for rank {rank}")
            axes = ctx.builder.const_i64(ctx.fresh_name("stack_axis"), [axis])
            parts = []
            for var in eqn.invars:
                val = ctx.get_value_for_var(var, name_hint=ctx.fresh_name("stack_in"))
                shape = [int(d) for d in var.aval.shape]
                shape.insert(axis, 1)
                part = ctx.builder.Unsqueeze(val, axes, _outputs=[ctx.fresh_name("stack_unsqueeze")])
                if dtype_of(val) is not None:
                    part.type = ir.TensorType(dtype_of(val))
                _stamp_type_and_shape(part, tuple(shape))
                _ensure_value_metadata(ctx, part)
                parts.append(part)
            out = ctx.builder.Concat(*parts, axis=axis, _outputs=[output_name(ctx, out_var, "stack_out")])
            finish(ctx, out, out_var, dtype_of(parts[0]))

    class TilePlugin(PrimitiveLeafPlugin):
        """``lax.tile_p`` (``tile[reps]``, one repeat per dimension) -> ``Tile``."""

        def lower(self, ctx, eqn) -> None:
            (x_var,), (out_var,) = eqn.invars, eqn.outvars
            reps = [int(r) for r in eqn.params["reps"]]
            if len(reps) != len(x_var.aval.shape):
                raise ValueError(f"tile: reps {reps} for an operand of rank {len(x_var.aval.shape)}")
            x = ctx.get_value_for_var(x_var, name_hint=ctx.fresh_name("tile_in"))
            repeats = ctx.builder.const_i64(ctx.fresh_name("tile_repeats"), np.asarray(reps, np.int64).tolist())
            out = ctx.builder.Tile(x, repeats, _outputs=[output_name(ctx, out_var, "tile_out")])
            finish(ctx, out, out_var, dtype_of(x))

    out = {}
    for name, cls, onnx_ops in (("stack", StackPlugin, ("Unsqueeze", "Concat")), ("tile", TilePlugin, ("Tile",))):
        plugin = cls()  # what jax2onnx's register_primitive does, without the global registration
        plugin.primitive = name
        plugin.metadata = {"jaxpr_primitive": name, "context": "primitives.lax", "component": name,
                           "onnx": [{"component": op} for op in onnx_ops]}
        out[name] = plugin
    return out
