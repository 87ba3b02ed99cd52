"""The native kernels on a sharded batch: each device runs them on its own samples.

XLA cannot partition an FFI custom call: on a mesh it gathers every operand onto every device and runs the
kernel on the whole batch there (correct, but each device repeats all the others' work). Where a mesh is
set (``jax.set_mesh(mesh)`` around the jitted step; :func:`jax.sharding.get_abstract_mesh` sees it while
tracing), :func:`per_batch_shard` runs a kernel's operation under ``jax.shard_map`` with its batch axis
split over the mesh's axes, so that each device calls the kernel on its local samples. Its derivatives
follow: the custom VJPs run per shard, and the gradients of the operands that are not split (weights) are
summed over the devices by the shard map's transpose (a ``psum``). Without a mesh, on a mesh of one device,
inside a ``shard_map`` over those axes already, or where the batch does not divide evenly, the operation is
called directly: the one-device program is unchanged.
"""
from __future__ import annotations

import math

import jax
from jax.sharding import PartitionSpec as P

__all__ = ["batch_axes", "per_batch_shard"]


def batch_axes(batch: int) -> tuple[str, ...]:
    """The axes of the current mesh to split a batch of ``batch`` samples over: its automatic axes of more than one
    device, where their product divides ``batch``; ``()`` where there is no such mesh (call the kernel directly)."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty:
        return ()
    axes = tuple(name for name, kind in zip(mesh.axis_names, mesh.axis_types)
                 if kind == jax.sharding.AxisType.Auto and mesh.shape[name] > 1)
    if not axes or batch % math.prod(mesh.shape[name] for name in axes):
        return ()
    return axes


def per_batch_shard(fn, *args, batched):
    """``fn(*args)``, with the arrays ``args[i]`` for which ``batched[i]`` split along their leading (batch) axis
    over :func:`batch_axes` (the others whole on every device); ``fn`` must return arrays whose leading axis is
    that batch, and must act on each sample alone (any batch-local operation)."""
    if len(batched) != len(args) or not any(batched):
        raise ValueError("per_batch_shard: batched needs one flag per argument, at least one True")
    batch = {a.shape[0] for a, b in zip(args, batched) if b}
    axes = batch_axes(batch.pop()) if len(batch) == 1 else ()
    if not axes:
        return fn(*args)
    spec = P(axes)
    in_specs = tuple(spec if b else P() for b in batched)
    # check_vma=False: the kernels' outputs carry no varying-axes record, and the transpose then sums the
    # cotangents of the unsplit operands over the devices (a psum), as their gradients need
    return jax.shard_map(fn, in_specs=in_specs, out_specs=spec, check_vma=False)(*args)
