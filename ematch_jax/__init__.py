"""ematch-jax: EMatch (ICCV 2025) in JAX/Flax.

Public names are imported lazily so that ``import ematch_jax`` (and the CLI's ``--help``) stays fast.
"""
from __future__ import annotations

import importlib

__version__ = "0.1.0"

_LAZY = {
    "voxel_grid": "ematch_jax.data.voxel",
    "subsample_events": "ematch_jax.data.voxel",
    "shorten_window": "ematch_jax.data.voxel",
    "Predictor": "ematch_jax.eval.predictor",
    "save_model": "ematch_jax.io.model_dir",
    "load_model": "ematch_jax.io.model_dir",
    "load_state_dict": "ematch_jax.io.torch_pth",
    "flow_metrics": "ematch_jax.eval.metrics",
    "disparity_metrics": "ematch_jax.eval.metrics",
    "evaluate": "ematch_jax.eval.evaluation",
    "load_exported": "ematch_jax.io.export",
    "load_onnx": "ematch_jax.io.onnx_export",
}


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'ematch_jax' has no attribute {name!r}")


__all__ = sorted(_LAZY) + ["__version__"]
