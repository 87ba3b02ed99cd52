"""On-disk voxel cache: every sample's two voxel grids (and its ground truth), precomputed.

Layout::

    CACHE/<task>/cache.json                        {"format", "task", "bins", "dt_us", "dtype", "sources"}
    CACHE/<task>/<train|test>/<seq>/NNNNNN.npy     (2, H, W, bins) v0 and v1, float32 or float16
    CACHE/<task>/<train|test>/<seq>/NNNNNN.gt.npy  flow (H, W, 3) float32 [u, v, valid] or
                                                   disparity (H, W) float32 (0 = invalid)

``NNNNNN`` is the sample's row in its sequence (``item["index"]``); ``train`` holds the training
folders' samples (splits ``train`` and ``val``), ``test`` the test folders'. One plain ``.npy`` per
sample: a single contiguous read, no decompression (``np.load``), and trivially atomic (written to
a temporary name, then ``os.replace``), so an interrupted ``cache-voxels`` resumes where it stopped
(a sample is done when its ``NNNNNN.npy`` exists; the ground truth is written first).

Exactness: ``float32`` (default) stores exactly the voxels the reader computes; ``float16`` halves
the size (DSEC 480x640x15: 18 MB instead of 37 MB a sample) at a relative error of at most 2**-11
(|v| < 65504; standardised voxels are far smaller). Ground truth is stored exactly (float32 holds
every 16-bit PNG code / 128 or / 256). A cache built with other ``bins`` / ``dt_us`` / ``dtype``
is invalid: readers refuse it, the builder deletes it and starts again.

MVSEC (:mod:`ematch_jax.data.mvsec`): the folder is named by what fixes the samples besides the recording,
``CACHE/mvsec_flow_dt<1|4>`` or ``CACHE/mvsec_disparity_w<window us>`` (one folder per protocol setting, so the
dt1, dt4, 100 ms and 22 ms samples never share files), its header adds ``data``, ``voxels`` (the release's MVSEC
formulation) and ``dt_images`` / ``window_us``, the samples lie under ``all/<seq>/NNNNNN.npy`` with ``NNNNNN`` the
image / depth frame number (a sample is the same in a split's training and test part), full frames (the
protocol's centre crop is applied when read), and disparity ground truth is ``(H, W, 2)`` ``[disparity, valid]``
(a depth beyond 14 fB m rounds to a valid disparity of 0).

Sources: ``sources["<train|test>/<seq>"]`` is the fingerprint of the data a sequence's samples were
made from (``DSECFlow.source_fingerprint``: rectify maps, event indices, sample times, ground-truth
files; ``MVSECFlow.source_fingerprint`` likewise for the HDF5 files and the calibration zip). It is
recorded before the sequence's first sample is written; a reader whose data has another
fingerprint refuses the cache (naming the sequence), and the builder deletes that sequence's samples
and makes them again. So a cache is never used for another dataset, or after the data changed.
"""
from __future__ import annotations

import json
import shutil
import threading
from pathlib import Path

import numpy as np

from ematch_jax.errors import DataError
from ematch_jax.io.files import replacing, write_text_atomic

__all__ = ["VoxelCache", "build_cache", "CACHE_FORMAT"]

CACHE_FORMAT = 2  # 2: per-sequence source fingerprints
_DTYPES = ("float32", "float16")

#: ``np.load`` parses each file's header with ``ast.literal_eval``; CPython 3.11's AST construction keeps its
#: recursion depth per interpreter, so the loader's prefetch threads parsing at once can fail with
#: "SystemError: AST constructor recursion depth mismatch" (python/cpython#106905): one load at a time
_NPY_LOAD_LOCK = threading.Lock()


def _atomic_save(path: Path, arr: np.ndarray) -> None:
    with replacing(path) as tmp, open(tmp, "wb") as f:
        np.save(f, arr, allow_pickle=False)


class VoxelCache:
    """One task's cache folder. Use :meth:`open` to read (checks the header), :meth:`create` to write."""

    def __init__(self, root, task: str, header: dict, name: str | None = None):
        self.base = Path(root)
        self.task = task
        self.name = name or task
        self.root = self.base / self.name
        self.header = header
        self.bins = int(header["bins"])
        self.dt_us = int(header["dt_us"]) if "dt_us" in header else None
        self.dtype = str(header["dtype"])
        # MVSEC: disparity ground truth keeps its mask beside it (valid pixels of disparity 0 exist)
        self.gt_with_valid = header.get("gt") == "value+valid"

    @staticmethod
    def _want(task, bins, dt_us, extra) -> dict:
        """The header fields a cache must match: format, task, bins, ``dt_us`` (DSEC) and ``extra`` (MVSEC's)."""
        want = {"format": CACHE_FORMAT, "task": task, "bins": int(bins)}
        if dt_us is not None:
            want["dt_us"] = int(dt_us)
        want.update(extra or {})
        return want

    @property
    def header_path(self) -> Path:
        return self.root / "cache.json"

    def _write_header(self) -> None:
        write_text_atomic(self.header_path, json.dumps(self.header, indent=2) + "\n")

    def check_sources(self, dataset) -> None:
        """Refuse the cache when a sequence of ``dataset`` it holds was cached from other data."""
        sources = self.header.get("sources", {})
        for seq in dataset.sequences:
            key = f"{dataset.cache_split}/{seq}"
            if key in sources and sources[key] != dataset.source_fingerprint(seq):
                raise DataError(f"{self.header_path}: the cached samples of {key} were made from other data than "
                                f"{dataset.root} (events, rectify map, timestamps or ground truth differ); rebuild "
                                f"with ematch-jax cache-voxels --data {dataset.root} --out {self.base}")

    def claim_sources(self, dataset) -> None:
        """Record ``dataset``'s sequences as this cache's sources; samples of a sequence cached from other
        data are deleted first (the builder's side of :meth:`check_sources`)."""
        sources = self.header.setdefault("sources", {})
        changed = False
        for seq in dataset.sequences:
            key = f"{dataset.cache_split}/{seq}"
            fp = dataset.source_fingerprint(seq)
            if sources.get(key) != fp:
                if (self.root / key).is_dir():
                    shutil.rmtree(self.root / key)
                sources[key] = fp
                changed = True
        if changed:
            self._write_header()

    @staticmethod
    def _read_header(path: Path) -> dict | None:
        if not path.is_file():
            return None
        try:
            doc = json.loads(path.read_text())
            if not isinstance(doc, dict):
                raise ValueError("not an object")
            return doc
        except (ValueError, UnicodeDecodeError) as e:
            raise DataError(f"{path}: unreadable cache header ({e})") from None

    @classmethod
    def open(cls, cache_dir, task: str, *, bins: int, dt_us: int | None = None, name: str | None = None,
             extra: dict | None = None) -> "VoxelCache":
        """Reader: the cache of ``task`` under ``cache_dir/<name or task>``, which must match ``bins``, ``dt_us``
        and the fields of ``extra``."""
        hpath = Path(cache_dir) / (name or task) / "cache.json"
        doc = cls._read_header(hpath)
        if doc is None:
            split = " --split SPLIT" if (extra or {}).get("data") == "mvsec" else ""
            raise DataError(f"{hpath}: no {task} voxel cache here (build it with: ematch-jax cache-voxels "
                            f"--data DIR --task {task}{split} --out {cache_dir})")
        want = cls._want(task, bins, dt_us, extra)
        diff = {k: (doc.get(k), v) for k, v in want.items() if doc.get(k) != v}
        if diff:
            built = ", ".join(f"{k}={a!r}" for k, (a, _) in diff.items())
            asked = ", ".join(f"{k}={b!r}" for k, (_, b) in diff.items())
            raise DataError(f"{hpath}: cache was built with {built} but {asked} is asked for; "
                            f"rebuild it with ematch-jax cache-voxels")
        if doc.get("dtype") not in _DTYPES:
            raise DataError(f"{hpath}: unknown cache dtype {doc.get('dtype')!r}")
        return cls(cache_dir, task, doc, name)

    @classmethod
    def create(cls, cache_dir, task: str, *, bins: int, dt_us: int | None = None, dtype: str = "float32",
               name: str | None = None, extra: dict | None = None) -> "VoxelCache":
        """Writer: reuse a matching cache (resume), or wipe one built with other settings."""
        if dtype not in _DTYPES:
            raise ValueError(f"dtype must be one of {_DTYPES}, got {dtype!r}")
        root = Path(cache_dir) / (name or task)
        hpath = root / "cache.json"
        want = dict(cls._want(task, bins, dt_us, extra), dtype=str(dtype))
        try:
            doc = cls._read_header(hpath) or {}
        except DataError:
            doc = {}
        if {k: doc.get(k) for k in want} != want or set(doc) - set(want) - {"sources"}:
            if root.exists():  # stale: other format / settings / dtype, or no header
                for sub in ("train", "test", "all"):
                    if (root / sub).is_dir():
                        shutil.rmtree(root / sub)
            root.mkdir(parents=True, exist_ok=True)
            cache = cls(cache_dir, task, dict(want, sources={}), name)
            cache._write_header()
            return cache
        return cls(cache_dir, task, doc, name)

    # -- samples ---------------------------------------------------------------------------------
    def path(self, split: str, seq: str, row: int) -> Path:
        return self.root / split / seq / f"{int(row):06d}.npy"

    def gt_path(self, split: str, seq: str, row: int) -> Path:
        return self.root / split / seq / f"{int(row):06d}.gt.npy"

    def has(self, split: str, seq: str, row: int) -> bool:
        return self.path(split, seq, row).is_file()

    def save(self, split: str, seq: str, row: int, v0: np.ndarray, v1: np.ndarray, gt: dict | None = None) -> None:
        """Store one sample (ground truth first, then the voxels: the voxel file marks it done)."""
        if gt:
            if self.task == "flow":
                g = np.concatenate([np.asarray(gt["flow"], np.float32),
                                    np.asarray(gt["valid"], np.float32)[..., None]], axis=-1)
            elif self.gt_with_valid:
                g = np.stack([np.asarray(gt["disparity"], np.float32), np.asarray(gt["valid"], np.float32)], -1)
            else:
                g = np.asarray(gt["disparity"], np.float32)
            _atomic_save(self.gt_path(split, seq, row), g)
        v = np.stack([np.asarray(v0), np.asarray(v1)]).astype(self.dtype)
        _atomic_save(self.path(split, seq, row), v)

    def load(self, split: str, seq: str, row: int) -> dict | None:
        """``{"v0", "v1"}`` float32 (plus ``flow``/``disparity`` and ``valid`` when cached), or None."""
        p = self.path(split, seq, row)
        if not p.is_file():
            return None
        v = self._load(p)
        if v.ndim != 4 or v.shape[0] != 2 or v.shape[-1] != self.bins:
            raise DataError(f"{p}: cached voxels have shape {v.shape}, expected (2, H, W, {self.bins})")
        out = {"v0": v[0].astype(np.float32), "v1": v[1].astype(np.float32)}
        g = self.gt_path(split, seq, row)
        if g.is_file():
            a = self._load(g)
            if self.task == "flow":
                out["flow"], out["valid"] = np.ascontiguousarray(a[..., :2]), a[..., 2] == 1
            elif self.gt_with_valid:
                out["disparity"], out["valid"] = np.ascontiguousarray(a[..., 0]), a[..., 1] == 1
            else:
                out["disparity"], out["valid"] = a, a > 0
        return out

    @staticmethod
    def _load(p: Path) -> np.ndarray:
        try:
            with _NPY_LOAD_LOCK:
                return np.load(p, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise DataError(f"{p}: corrupt cache file ({e}); delete it and run cache-voxels again") from None


def build_cache(dataset, out, *, dtype: str = "float32", progress: bool = True, log=print) -> dict:
    """Write every sample of ``dataset`` (a ``DSECFlow`` / ``DSECDisparity``, or an ``MVSECFlow`` /
    ``MVSECDisparity``: their ``cache_key()``, ``cache_row(i)`` and ``cache_entry(i)``) into the cache ``out``.

    Resumable: samples already cached are skipped. Returns counts ``{"written", "skipped", "total"}``.
    """
    cache = VoxelCache.create(out, dtype=dtype, **dataset.cache_key())
    cache.claim_sources(dataset)
    split = dataset.cache_split
    todo = [i for i in range(len(dataset)) if not cache.has(split, *dataset.cache_row(i))]
    it = todo
    if progress:
        from tqdm import tqdm

        it = tqdm(todo, desc=f"cache {dataset.task} {dataset.split}", unit="sample")
    for i in it:
        seq, row, v0, v1, gt = dataset.cache_entry(i)
        cache.save(split, seq, row, v0, v1, gt)
    stats = {"written": len(todo), "skipped": len(dataset) - len(todo), "total": len(dataset)}
    if log:
        log(f"cache-voxels: {dataset.task} {dataset.split}: {stats['written']} written, {stats['skipped']} already "
            f"there, {stats['total']} samples -> {cache.root}")
    return stats
