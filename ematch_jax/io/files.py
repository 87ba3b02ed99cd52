"""Writing files so that a reader never sees half of one: JSON of NumPy/JAX values, written atomically."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["jsonable", "temporary_beside", "tree_fingerprint", "write_json_atomic"]


def jsonable(x, *, finite: bool = False):
    """``x`` with NumPy and JAX scalars and arrays, paths and tuples turned into JSON types (dict keys to
    str). ``finite``: non-finite floats become the strings ``'nan'``, ``'inf'``, ``'-inf'`` (strict JSON
    has none; else they stay floats, which ``json`` writes as ``NaN`` / ``Infinity``)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v, finite=finite) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v, finite=finite) for v in x]
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    if isinstance(x, (np.ndarray, np.generic)) or (hasattr(x, "shape") and hasattr(x, "dtype")):
        x = np.asarray(x)
        return jsonable(x.tolist() if x.ndim else x.item(), finite=finite)
    if finite and isinstance(x, float) and not np.isfinite(x):
        return str(x)
    return x


def temporary_beside(path) -> Path:
    """A hidden temporary name in ``path``'s folder, unique to this process: write there, then ``os.replace``."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{os.getpid()}")


def write_json_atomic(path, doc, *, sort_keys: bool = False, indent: int = 2, finite: bool = False) -> Path:
    """Write ``jsonable(doc, finite=finite)`` to ``path`` (its folder made) through a temporary file and a
    rename; other objects are written as their ``str``. Returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_beside(path)
    try:
        tmp.write_text(json.dumps(jsonable(doc, finite=finite), indent=indent, sort_keys=sort_keys, default=str) + "\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def tree_fingerprint(tree) -> str:
    """A hash of a pytree of arrays (every leaf's path, dtype, shape and bytes): which parameters made an output."""
    import hashlib

    import jax

    h = hashlib.sha256()
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    for path, leaf in sorted(leaves, key=lambda kv: jax.tree_util.keystr(kv[0])):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{jax.tree_util.keystr(path)} {a.dtype.str} {a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:32]
