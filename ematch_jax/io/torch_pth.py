"""Read PyTorch ``torch.save`` checkpoints without torch.

Two on-disk formats are understood:

* the zip format (PyTorch >= 1.6, the default): ``<top>/data.pkl`` holds the pickled object,
  ``<top>/data/<key>`` the raw bytes of each storage, ``<top>/byteorder`` their byte order
  (``little`` when absent). The top folder's name varies with the file name it was saved under.
* the legacy format (``_use_new_zipfile_serialization=False``): a magic number, a protocol
  version and a system-info pickle, then the object pickle, the list of storage keys and the
  storages themselves (each an int64 element count then its bytes).

The pickles are read by an :class:`pickle.Unpickler` whose ``find_class`` only hands out a short
whitelist (tensor rebuilders, storage types, ``OrderedDict``, a few NumPy scalar constructors), so
that no pickled code is ever executed: any other class raises :class:`CheckpointError`.
Tensors come back as NumPy arrays in their stored dtype (``bfloat16`` via ``ml_dtypes``),
with their strides and storage offsets honoured (always a fresh, C-contiguous copy).
"""
from __future__ import annotations

import collections
import io
import os
import pickle
import struct
import tarfile
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ematch_jax.errors import CheckpointError

__all__ = ["load_state_dict", "load_object", "extract_state_dict"]

_LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
_LEGACY_PROTOCOL = 1001


def _bfloat16():
    import ml_dtypes  # ships with jax

    return np.dtype(ml_dtypes.bfloat16)


# storage class name -> NumPy dtype (a callable so that bfloat16 is only imported when met)
_STORAGE_DTYPES: dict[str, Any] = {
    "HalfStorage": np.float16,
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "BFloat16Storage": _bfloat16,
    "ByteStorage": np.uint8,
    "CharStorage": np.int8,
    "ShortStorage": np.int16,
    "IntStorage": np.int32,
    "LongStorage": np.int64,
    "BoolStorage": np.bool_,
    "ComplexFloatStorage": np.complex64,
    "ComplexDoubleStorage": np.complex128,
    "UntypedStorage": np.uint8,
}

# torch dtype name -> NumPy dtype (for _rebuild_tensor_v3 and dtype-carrying pickles)
_TORCH_DTYPES: dict[str, Any] = {
    "float16": np.float16, "half": np.float16,
    "float32": np.float32, "float": np.float32,
    "float64": np.float64, "double": np.float64,
    "bfloat16": _bfloat16,
    "uint8": np.uint8, "int8": np.int8, "int16": np.int16, "short": np.int16,
    "int32": np.int32, "int": np.int32, "int64": np.int64, "long": np.int64,
    "uint16": np.uint16, "uint32": np.uint32, "uint64": np.uint64,
    "bool": np.bool_, "complex64": np.complex64, "complex128": np.complex128,
}


def _np_dtype(spec) -> np.dtype:
    return spec() if callable(spec) and not isinstance(spec, type) else np.dtype(spec)


class _StorageType:
    """Stand-in for ``torch.FloatStorage`` & co.: only carries the element dtype."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _np_dtype(_STORAGE_DTYPES[name])

    def __repr__(self):
        return f"torch.{self.name}"


class _TorchDType:
    """Stand-in for ``torch.float32`` & co."""

    def __init__(self, name: str):
        self.name = name
        self.dtype = _np_dtype(_TORCH_DTYPES[name])


class _Storage:
    """A flat storage: ``data`` (1-D NumPy array of ``dtype``), filled now (zip) or later (legacy)."""

    def __init__(self, dtype: np.dtype, numel: int, key: str):
        self.dtype = np.dtype(dtype)
        self.numel = int(numel)
        self.key = key
        self.data: np.ndarray | None = None


class _TensorRef:
    """A tensor to be cut from its storage once every storage is loaded."""

    def __init__(self, storage, offset, size, stride, dtype=None):
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)
        self.dtype = dtype  # override (v3 rebuild from an untyped storage)


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_tensor(storage, storage_offset, size, stride):
    return _TensorRef(storage, storage_offset, size, stride)


def _rebuild_tensor_v3(storage, storage_offset, size, stride, requires_grad, backward_hooks, dtype, metadata=None):
    return _TensorRef(storage, storage_offset, size, stride, dtype=getattr(dtype, "dtype", None))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


def _rebuild_parameter_with_state(data, requires_grad, backward_hooks, state):
    return data


def _numpy_scalar(dtype, data=None):
    dtype = np.dtype(dtype)
    if data is None:
        return dtype.type(0)
    return np.frombuffer(data if isinstance(data, bytes) else bytes(data), dtype=dtype, count=1)[0]


def _codecs_encode(obj, encoding="utf-8"):
    # what NumPy scalars pickled under protocol 2 use to carry their bytes
    return obj.encode(encoding)


_SAFE_GLOBALS: dict[tuple[str, str], Any] = {
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v3"): _rebuild_tensor_v3,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter_with_state,
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("builtins", "set"): set,
    ("builtins", "frozenset"): frozenset,
    ("builtins", "slice"): slice,
    ("builtins", "complex"): complex,
    ("__builtin__", "set"): set,
    ("numpy.core.multiarray", "scalar"): _numpy_scalar,
    ("numpy._core.multiarray", "scalar"): _numpy_scalar,
    ("numpy", "dtype"): np.dtype,
    ("_codecs", "encode"): _codecs_encode,
}


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file, *, source: str, load_storage):
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._load_storage = load_storage

    def find_class(self, module: str, name: str):
        if (module, name) in _SAFE_GLOBALS:
            return _SAFE_GLOBALS[(module, name)]
        if module in ("torch", "torch.storage", "torch.cuda") and name in _STORAGE_DTYPES:
            return _StorageType(name)
        if module == "torch" and name in _TORCH_DTYPES:
            return _TorchDType(name)
        raise CheckpointError(
            f"{self._source}: unsupported pickled class {module}.{name}; only tensors, storages and "
            "plain containers are read (arbitrary pickled code is never executed)"
        )

    def persistent_load(self, pid):
        if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise CheckpointError(f"{self._source}: unsupported persistent id {pid!r:.80}")
        return self._load_storage(pid)


def _check_storage_pid(pid, source: str):
    if len(pid) < 5:
        raise CheckpointError(f"{source}: malformed storage record {pid!r:.80}")
    storage_type = pid[1]
    if isinstance(storage_type, _TorchDType):  # newer files may name a dtype instead of a class
        return storage_type.dtype
    if not isinstance(storage_type, _StorageType):
        raise CheckpointError(f"{source}: storage record with unknown type {storage_type!r:.80}")
    return storage_type.dtype


# ----------------------------------------------------------------------------------------------- zip


def _zip_prefix(names: list[str], source: str) -> str:
    pkls = [n for n in names if n == "data.pkl" or n.endswith("/data.pkl")]
    if not pkls:
        raise CheckpointError(f"{source}: no data.pkl in the zip archive: not a torch.save file")
    pkl = min(pkls, key=len)  # the top-level one
    return pkl[: -len("data.pkl")]


def _load_zip(path: Path, source: str) -> Any:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise CheckpointError(f"{source}: cannot open as a zip archive ({e})") from None
    with zf:
        names = zf.namelist()
        prefix = _zip_prefix(names, source)
        byteorder = "little"
        if prefix + "byteorder" in names:
            byteorder = zf.read(prefix + "byteorder").decode("ascii", "replace").strip()
            if byteorder not in ("little", "big"):
                raise CheckpointError(f"{source}: unknown byte order {byteorder!r}")
        storages: dict[str, _Storage] = {}

        def load_storage(pid):
            dtype = _check_storage_pid(pid, source)
            key, numel = str(pid[2]), int(pid[4])
            if key in storages:
                return storages[key]
            name = f"{prefix}data/{key}"
            try:
                raw = zf.read(name)
            except KeyError:
                raise CheckpointError(f"{source}: storage {name} is missing from the archive") from None
            except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
                raise CheckpointError(f"{source}: storage {name} is corrupt ({e})") from None
            need = numel * dtype.itemsize
            if len(raw) < need:
                raise CheckpointError(
                    f"{source}: storage {name} is truncated: {len(raw)} bytes, {need} expected "
                    f"({numel} x {dtype})"
                )
            st = _Storage(dtype, numel, key)
            st.data = np.frombuffer(raw, dtype=dtype.newbyteorder("<" if byteorder == "little" else ">"), count=numel)
            storages[key] = st
            return st

        try:
            pkl = zf.read(prefix + "data.pkl")
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
            raise CheckpointError(f"{source}: {prefix}data.pkl is corrupt ({e})") from None
        obj = _unpickle(io.BytesIO(pkl), source, load_storage)
    return _materialize(obj, source)


def _unpickle(f, source: str, load_storage):
    try:
        return _RestrictedUnpickler(f, source=source, load_storage=load_storage).load()
    except CheckpointError:
        raise
    except Exception as e:  # truncated / garbled pickle streams raise all sorts of things
        raise CheckpointError(f"{source}: corrupt pickle data ({type(e).__name__}: {e})") from None


# -------------------------------------------------------------------------------------------- legacy


def _load_legacy(path: Path, source: str) -> Any:
    with open(path, "rb") as f:
        def header():
            return _unpickle(f, source, lambda pid: (_ for _ in ()).throw(
                CheckpointError(f"{source}: unexpected storage in the file header")))

        magic = header()
        if magic != _LEGACY_MAGIC:
            raise CheckpointError(f"{source}: not a PyTorch checkpoint (bad magic number)")
        protocol = header()
        if protocol != _LEGACY_PROTOCOL:
            raise CheckpointError(f"{source}: unsupported legacy protocol version {protocol!r}")
        header()  # sys_info: endianness and type sizes; PyTorch only ever wrote little-endian here
        storages: dict[str, _Storage] = {}
        views: list[tuple[_Storage, _Storage, int]] = []

        def load_storage(pid):
            dtype = _check_storage_pid(pid, source)
            key, numel = str(pid[2]), int(pid[4])
            view = pid[5] if len(pid) > 5 else None
            if key not in storages:
                storages[key] = _Storage(dtype, numel, key)
            root = storages[key]
            if view is not None:  # (view_key, offset, view_size): a slice of the root storage
                vkey, voffset, vsize = view
                v = _Storage(dtype, int(vsize), str(vkey))
                views.append((v, root, int(voffset)))
                return v
            return root

        obj = _unpickle(f, source, load_storage)
        keys = _unpickle(f, source, load_storage)
        if not isinstance(keys, list):
            raise CheckpointError(f"{source}: corrupt legacy checkpoint (no storage key list)")
        for key in keys:
            st = storages.get(str(key))
            if st is None:
                raise CheckpointError(f"{source}: storage {key!r} listed but never referenced")
            head = f.read(8)
            if len(head) < 8:
                raise CheckpointError(f"{source}: truncated: storage {key} is missing")
            (numel,) = struct.unpack("<q", head)
            need = numel * st.dtype.itemsize
            raw = f.read(need)
            if len(raw) < need or numel < st.numel:
                raise CheckpointError(
                    f"{source}: storage {key} is truncated: {len(raw)} bytes, {need} expected"
                )
            st.data = np.frombuffer(raw, dtype=st.dtype.newbyteorder("<"), count=numel)
        for v, root, offset in views:
            if root.data is None or offset + v.numel > root.data.size:
                raise CheckpointError(f"{source}: storage view {v.key} exceeds its storage {root.key}")
            v.data = root.data[offset: offset + v.numel]
    return _materialize(obj, source)


# ------------------------------------------------------------------------------------------- tensors


def _tensor(ref: _TensorRef, source: str) -> np.ndarray:
    st = ref.storage
    if not isinstance(st, _Storage) or st.data is None:
        raise CheckpointError(f"{source}: tensor refers to a storage that was never stored")
    data = st.data
    if ref.dtype is not None and ref.dtype != data.dtype:  # v3: typed view of untyped bytes
        data = data.view(ref.dtype.newbyteorder(data.dtype.byteorder if data.dtype.byteorder in "<>" else "="))
    if len(ref.size) != len(ref.stride):
        raise CheckpointError(f"{source}: tensor with size {ref.size} but stride {ref.stride}")
    if any(s < 0 for s in ref.size) or any(s < 0 for s in ref.stride) or ref.offset < 0:
        raise CheckpointError(f"{source}: tensor with negative size/stride/offset")
    numel = int(np.prod(ref.size, dtype=np.int64))
    if numel == 0:
        return np.zeros(ref.size, dtype=data.dtype.newbyteorder("="))
    last = ref.offset + sum((n - 1) * s for n, s in zip(ref.size, ref.stride))
    if last >= data.size:
        raise CheckpointError(
            f"{source}: tensor of size {ref.size} (stride {ref.stride}, offset {ref.offset}) runs past "
            f"the end of storage {st.key} ({data.size} elements): truncated or corrupt file"
        )
    item = data.dtype.itemsize
    view = np.lib.stride_tricks.as_strided(
        data[ref.offset:], shape=ref.size, strides=tuple(s * item for s in ref.stride), writeable=False
    )
    return np.ascontiguousarray(view, dtype=data.dtype.newbyteorder("="))


def _materialize(obj, source: str):
    memo: dict[int, Any] = {}

    def walk(o):
        if isinstance(o, _TensorRef):
            if id(o) not in memo:
                memo[id(o)] = _tensor(o, source)
            return memo[id(o)]
        if isinstance(o, collections.OrderedDict):
            out = collections.OrderedDict((k, walk(v)) for k, v in o.items())
            if hasattr(o, "_metadata"):
                out._metadata = o._metadata  # type: ignore[attr-defined]
            return out
        if isinstance(o, dict):
            return {k: walk(v) for k, v in o.items()}
        if isinstance(o, list):
            return [walk(v) for v in o]
        if isinstance(o, tuple):
            return tuple(walk(v) for v in o)
        if isinstance(o, (_Storage, _StorageType, _TorchDType)):
            raise CheckpointError(f"{source}: bare storages/dtypes outside tensors are not supported")
        return o

    return walk(obj)


# ---------------------------------------------------------------------------------------------- API


def load_object(path: str | os.PathLike) -> Any:
    """Unpickle a whole ``torch.save`` file (either format); tensors become NumPy arrays.

    Raises :class:`CheckpointError` naming the file on any problem (missing, not a checkpoint,
    unsupported pickled class, missing or truncated storage, corrupt data).
    """
    path = Path(path)
    source = str(path)
    if path.is_dir():
        raise CheckpointError(f"{source}: is a folder, expected a .pth file (torch.save's output)")
    if not path.is_file():
        raise CheckpointError(f"{source}: no such file")
    with open(path, "rb") as f:
        head = f.read(8)
    if not head:
        raise CheckpointError(f"{source}: empty file")
    if head.startswith(b"PK"):
        return _load_zip(path, source)
    if head[:1] == b"\x80":  # a pickle: the legacy format starts with the pickled magic number
        return _load_legacy(path, source)
    if tarfile.is_tarfile(path):
        raise CheckpointError(f"{source}: the pre-1.0 tar checkpoint format is not supported; "
                              "re-save it with a recent PyTorch")
    raise CheckpointError(f"{source}: not a PyTorch checkpoint (neither a zip archive nor a pickle)")


def extract_state_dict(obj: Any, source: str = "checkpoint") -> dict[str, np.ndarray]:
    """The state dict inside an unpickled checkpoint: ``obj`` itself, or ``obj["model"]`` /
    ``obj["state_dict"]`` / ``obj["model_state_dict"]``; a DataParallel ``module.`` prefix is
    stripped. Values must all be arrays."""
    if not isinstance(obj, dict):
        raise CheckpointError(f"{source}: holds a {type(obj).__name__}, not a state dict")
    sd = obj
    for key in ("model", "state_dict", "model_state_dict"):
        if key in obj and isinstance(obj[key], dict):
            sd = obj[key]
            break
    arrays = {k: v for k, v in sd.items() if isinstance(v, np.ndarray)}
    if not arrays:
        raise CheckpointError(
            f"{source}: no tensors found (top-level keys: {', '.join(map(str, list(obj)[:10]))})"
        )
    others = [k for k in sd if k not in arrays]
    if others:
        raise CheckpointError(f"{source}: state dict entries that are not tensors: {', '.join(map(str, others[:5]))}")
    if all(isinstance(k, str) and k.startswith("module.") for k in arrays):
        arrays = {k[len("module."):]: v for k, v in arrays.items()}
    return dict(arrays)


def load_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """``{name: array}`` of a PyTorch checkpoint, read without torch.

    Accepts a bare ``state_dict`` or a dict holding it under ``"model"`` (or ``"state_dict"``);
    strips a DataParallel ``module.`` prefix. Arrays keep their stored dtype and PyTorch layout
    (conv ``[out, in, kh, kw]``, linear ``[out, in]``); cast them yourself.
    """
    return extract_state_dict(load_object(path), str(path))
