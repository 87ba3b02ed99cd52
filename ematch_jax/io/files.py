"""Writing files so that a reader never sees half of one: JSON of NumPy/JAX values, written atomically."""
from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np

__all__ = ["check_writable", "jsonable", "os_error_line", "shape_mismatch", "temporary_beside", "tree_fingerprint",
           "write_json_atomic"]

#: errors of writing that a user fixes outside the program (a full disk, a read-only or foreign folder)
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}
_MIN_FREE_BYTES = 1 << 20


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


def check_writable(path, what: str = "output") -> None:
    """Raise a one-line ``UserFacingError`` unless ``path`` (a file or folder, existing or not) can be written:
    its nearest existing ancestor must be a folder, writable, on a file system with free space. Run before
    computing, so a long run does not end on its output."""
    from ematch_jax.errors import UserFacingError

    path = Path(path).absolute()
    target = path
    if path.exists() and not path.is_dir():
        target = path.parent  # an existing file is replaced through a temporary file beside it
    while not target.exists():
        target = target.parent
    if not target.is_dir():
        raise UserFacingError(f"{path}: cannot write the {what}: {target} is a file, not a folder")
    if not os.access(target, os.W_OK | os.X_OK):
        ro = ""
        try:
            ro = " (read-only file system)" if os.statvfs(target).f_flag & os.ST_RDONLY else ""
        except OSError:
            pass
        raise UserFacingError(f"{path}: cannot write the {what}: {target} is not writable{ro}")
    try:
        free = shutil.disk_usage(target).free
    except OSError:
        return
    if free < _MIN_FREE_BYTES:
        raise UserFacingError(f"{path}: cannot write the {what}: no space left on the device of {target} "
                              f"({free} bytes free)")


def os_error_line(e: BaseException) -> str | None:
    """``"<path>: <reason>"`` for a full disk, read-only file system or denied permission anywhere in ``e``'s
    chain of causes (libraries often wrap the ``OSError``), else None."""
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in WRITE_ERRNOS:
            where = e.filename or "output"
            return f"{where}: {(e.strerror or os.strerror(e.errno)).lower()}"
        e = e.__cause__ or e.__context__
    return None


def shape_mismatch(expected: dict, got: dict, *, limit: int = 6) -> str | None:
    """How two ``name -> shape`` maps differ (``"2 missing (a, b); 1 unexpected (c); mis-shaped: d (3,) vs (4,)"``),
    or None when they agree; a ``None`` shape in ``got`` is unknown and not compared."""
    def few(names):
        return ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")

    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    reshaped = sorted(k for k in set(expected) & set(got)
                      if got[k] is not None and tuple(got[k]) != tuple(expected[k]))
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing ({few(missing)})")
    if extra:
        parts.append(f"{len(extra)} unexpected ({few(extra)})")
    if reshaped:
        parts.append("mis-shaped: " + ", ".join(f"{k} {tuple(got[k])} vs {tuple(expected[k])}" for k in reshaped[:limit]))
    return "; ".join(parts) or None
