"""ematch-jax: EMatch (ICCV 2025) in JAX/Flax.

Public names are imported lazily so that ``import ematch_jax`` (and the CLI's ``--help``) stays fast.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "voxel_grid": "ematch_jax.voxel",
    "subsample_events": "ematch_jax.voxel",
    "shorten_window": "ematch_jax.voxel",
    "Predictor": "ematch_jax.inference",
    "save_model": "ematch_jax.checkpoint",
    "load_model": "ematch_jax.checkpoint",
    "load_state_dict": "ematch_jax.torch_pth",
    "flow_metrics": "ematch_jax.metrics",
    "disparity_metrics": "ematch_jax.metrics",
    "evaluate": "ematch_jax.evaluation",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ematch_jax' has no attribute {name!r}")


__all__ = sorted(_LAZY) + ["__version__"]
