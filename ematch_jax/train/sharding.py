"""Where every array of training lives: the mesh, the sharding rules, multi-host batches. One place.

Data parallelism over a 1-D mesh ``jax.make_mesh((n,), ('data',))``:

- batch arrays are sharded on their leading (batch) axis over ``'data'``;
- parameters and optimiser state follow :data:`PARAM_RULES` (``'replicated'`` by default). A new rule
  (e.g. FSDP: shard each large parameter's biggest divisible axis over ``'data'``) is one more entry in
  that table; ``'fsdp'`` is provided as the example. The step function is the same for every rule:
  XLA inserts the collectives (all-reduce of gradients for replicated parameters).

The same code runs on one CPU, on 8 fake CPU devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=8``, set before jax starts) and on many GPUs.

Multi-host (several processes, each with its local accelerators): call :func:`maybe_initialize_distributed`
first (``--multihost`` or ``EMATCH_MULTIHOST=1``; it calls ``jax.distributed.initialize()``, which reads
the coordinator address, process count and id from the cluster environment (SLURM, TPU pods, or
``JAX_COORDINATOR_ADDRESS``/``JAX_NUM_PROCESSES``/``JAX_PROCESS_ID``). The mesh then spans all
processes' devices. Each process loads only its slice of every global batch (``global_batch //
process_count`` samples, see :func:`local_batch_size`) and :func:`put_batch` assembles the global array
with ``jax.make_array_from_process_local_data``; the global batch size must be divisible by the number
of devices. Each process's loader draws from its own seed (``seed + 104729 * process_index``), so the
data order of a multi-host run depends on the number of processes (a single-process run's does not
depend on its number of devices). Checkpoints are written collectively by Orbax (every process calls save; process 0 writes
the metadata), TensorBoard/JSON logs only by process 0.
"""
from __future__ import annotations

import os
from typing import Any, Callable

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

DATA_AXIS = "data"


def make_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A 1-D ``('data',)`` mesh over the first ``num_devices`` devices (all by default), Auto axes."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if not 1 <= n <= len(devices):
        from ematch_jax.errors import SettingsError

        raise SettingsError(f"num_devices={n}: expected 1 to {len(devices)} (this machine has {len(devices)} "
                            f"{jax.default_backend()} device(s)), or none for all of them")
    return jax.make_mesh((n,), (DATA_AXIS,), axis_types=(jax.sharding.AxisType.Auto,), devices=devices[:n])


# ---------------------------------------------------------------- parameter rules
def _replicated(mesh, path, leaf) -> P:
    return P()


def _fsdp(mesh, path, leaf, min_size: int = 2**16) -> P:
    """Shard the largest axis divisible by the mesh size, for leaves of at least ``min_size`` values."""
    n = mesh.shape[DATA_AXIS]
    shape = getattr(leaf, "shape", ())
    if n == 1 or int(np.prod(shape)) < min_size:
        return P()
    for axis in sorted(range(len(shape)), key=lambda a: -shape[a]):
        if shape[axis] % n == 0:
            spec = [None] * len(shape)
            spec[axis] = DATA_AXIS
            return P(*spec)
    return P()


PARAM_RULES: dict[str, Callable[[Any, Any, Any], P]] = {
    "replicated": _replicated,
    "fsdp": _fsdp,
}


def tree_shardings(mesh, tree, rule: str = "replicated"):
    """A tree of ``NamedSharding`` matching ``tree`` (parameters, optimiser state, a TrainState).

    Scalars and small leaves are replicated by every rule.
    """
    fn = PARAM_RULES[rule]

    def one(path, leaf):
        if getattr(leaf, "ndim", 0) == 0:
            return NamedSharding(mesh, P())
        return NamedSharding(mesh, fn(mesh, path, leaf))

    return jax.tree_util.tree_map_with_path(one, tree)


def batch_sharding(mesh) -> NamedSharding:
    """Leading axis over ``'data'``, the rest replicated."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


# ---------------------------------------------------------------- batches and hosts
def local_batch_size(global_batch: int, mesh) -> int:
    """Samples this process loads per step; checks divisibility by the devices and processes."""
    n_dev = mesh.devices.size
    if global_batch % n_dev:
        raise ValueError(f"batch size {global_batch} is not divisible by the {n_dev} devices of the mesh")
    return global_batch // jax.process_count()


def put_batch(batch: dict[str, np.ndarray], mesh) -> dict[str, jax.Array]:
    """Host NumPy batch -> global arrays sharded over ``'data'``.

    Single process: ``batch`` is the whole global batch (``jax.device_put``). Several processes:
    ``batch`` is this process's slice and the global batch is ``process_count`` times larger
    (``jax.make_array_from_process_local_data``).
    """
    sharding = batch_sharding(mesh)
    if jax.process_count() == 1:
        return {k: jax.device_put(np.asarray(v), sharding) for k, v in batch.items()}
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        global_shape = (v.shape[0] * jax.process_count(),) + v.shape[1:]
        out[k] = jax.make_array_from_process_local_data(sharding, v, global_shape)
    return out


def multihost_requested(flag: bool = False) -> bool:
    """``--multihost`` or ``EMATCH_MULTIHOST`` in (1, true, yes)."""
    return bool(flag) or os.environ.get("EMATCH_MULTIHOST", "").lower() in ("1", "true", "yes")


def maybe_initialize_distributed(flag: bool = False) -> bool:
    """``jax.distributed.initialize()`` when multi-host is requested (once); returns whether it ran."""
    if not multihost_requested(flag):
        return False
    try:
        jax.distributed.initialize()
    except RuntimeError as e:  # already initialised
        if "already" not in str(e).lower():
            raise
    return True


def is_main_process() -> bool:
    return jax.process_index() == 0
