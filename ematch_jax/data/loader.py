"""Deterministic, resumable batch loader with background prefetch.

``Loader(dataset, batch_size=..., task=...)`` turns a map-style dataset (``len`` + ``[i]`` giving
dicts of NumPy arrays, e.g. :class:`ematch_jax.data.dsec.DSECFlow`) into batches::

    batch = {"v0": (B, H, W, bins) float32, "v1": (B, H, W, bins) float32,
             "valid": (B, H, W) bool, "flow": (B, H, W, 2) float32}   # or "disparity": (B, H, W)

``loader.batch(step)`` is a pure function of ``(seed, step)``: step ``s`` belongs to epoch
``s // steps_per_epoch``, whose sample order is a permutation drawn from ``(seed, epoch)``
(``shuffle=False``: dataset order); sample ``slot`` of the batch is augmented with a generator
seeded by ``(seed, step, slot)``. Resuming at step ``S`` therefore reproduces exactly the batches
an uninterrupted run would have seen, whatever ``num_threads`` / ``prefetch``. Each epoch drops the
``len % batch_size`` samples left over by its permutation (like ``drop_last``; a dataset smaller
than a batch wraps around).

``loader.iterate(start_step)`` yields ``(step, batch)`` forever, ``prefetch`` batches ahead on
``num_threads`` worker threads (HDF5 reads and NumPy voxelisation / resizing release the GIL for
most of their time). ``loader.iterate_epoch()`` is one ordered pass without augmentation for
validation / prediction: every sample once, the last batch possibly smaller, with the samples'
metadata (``index``, ``sequence``, timestamps, ``file_index``...) stacked alongside. Call
``close()`` (or use ``with Loader(...) as loader:``) to stop the workers.
"""
from __future__ import annotations

import threading
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Iterator

import numpy as np

from ematch_jax.data.augment import (AugmentConfig, apply, center_crop_params, resample_image, resample_sparse,
                                     sample_params)
from ematch_jax.errors import DataError

GT_KEY = {"flow": "flow", "disparity": "disparity"}
_PERM_STREAM, _AUG_STREAM = 1, 2


def collate(items: list[dict]) -> dict[str, np.ndarray]:
    """Stack a list of sample dicts key by key: arrays -> ``(B, ...)``, scalars / strings -> ``(B,)``."""
    out = {}
    for key in items[0]:
        values = [it[key] for it in items]
        if isinstance(values[0], np.ndarray) and values[0].ndim > 0:
            out[key] = np.stack(values)
        else:
            out[key] = np.asarray(values)
    return out


class Loader:
    """See the module docstring. ``crop_size (h, w)``: training crop (always applied when given;
    ``None``: the dataset's own size). ``augment=False``: no random transform, a centred crop."""

    def __init__(self, dataset, *, batch_size: int, task: str, crop_size: tuple[int, int] | None = None,
                 augment: bool = True, seed: int = 0, shuffle: bool = True, prefetch: int = 2,
                 num_threads: int = 1, augment_config: AugmentConfig | None = None):
        if task not in GT_KEY:
            raise ValueError(f"task must be 'flow' or 'disparity', got {task!r}")
        if int(batch_size) < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if int(seed) < 0:
            raise ValueError(f"seed must be >= 0, got {seed}")
        self.dataset = dataset
        self.size = len(dataset)
        if self.size == 0:
            raise DataError(f"{_name(dataset)}: the dataset is empty")
        self.batch_size = int(batch_size)
        self.task = task
        self.crop_size = None if crop_size is None else (int(crop_size[0]), int(crop_size[1]))
        if self.crop_size is not None:
            self._check_crop(self._frame_size())
        self.augment = bool(augment)
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.prefetch = max(int(prefetch), 0)
        self.num_threads = max(int(num_threads), 1)
        self.augment_config = augment_config or AugmentConfig()
        self._executor: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False
        self._perm_cache: dict[int, np.ndarray] = {}

    # ------------------------------------------------------------------------------ schedule
    @property
    def steps_per_epoch(self) -> int:
        return max(1, self.size // self.batch_size)

    def epoch_order(self, epoch: int) -> np.ndarray:
        """Sample order of ``epoch`` ``(len(dataset),)`` int64: a permutation from ``(seed, epoch)``."""
        with self._lock:
            order = self._perm_cache.get(epoch)
            if order is None:
                if self.shuffle:
                    order = np.random.default_rng([self.seed, _PERM_STREAM, int(epoch)]).permutation(self.size)
                else:
                    order = np.arange(self.size, dtype=np.int64)
                if len(self._perm_cache) > 4:
                    self._perm_cache.clear()
                self._perm_cache[epoch] = order
            return order

    def indices(self, step: int) -> np.ndarray:
        """Dataset indices ``(batch_size,)`` of the batch at ``step``."""
        if step < 0:
            raise ValueError(f"step must be >= 0, got {step}")
        epoch, within = divmod(int(step), self.steps_per_epoch)
        order = self.epoch_order(epoch)
        pos = np.arange(within * self.batch_size, (within + 1) * self.batch_size) % self.size
        return order[pos]

    # ------------------------------------------------------------------------------ samples
    def _frame_size(self) -> tuple[int, int] | None:
        """``(H, W)`` of the dataset's frames where it says without reading a sample (``frame_size()``)."""
        fs = getattr(self.dataset, "frame_size", None)
        if not callable(fs):
            return None
        try:
            h, w = fs()[:2]
            return int(h), int(w)
        except (OSError, KeyError, IndexError, TypeError, ValueError, AttributeError):
            return None  # e.g. event files absent (voxel cache only): checked per sample instead

    def _check_crop(self, frame_hw, where: str = "") -> None:
        """A training crop larger than the frames would be a silent upscale (or zero padding): refuse it."""
        if frame_hw is None or self.crop_size is None:
            return
        (ch, cw), (h, w) = self.crop_size, (int(frame_hw[0]), int(frame_hw[1]))
        if ch > h or cw > w:
            raise DataError(f"{_name(self.dataset)}{where}: crop {ch}x{cw} is larger than the frames ({h}x{w}); "
                            f"choose a crop of at most {h}x{w} (--set crop=HxW)")

    def _item(self, index: int) -> dict:
        item = self.dataset[int(index)]
        key = GT_KEY[self.task]
        for k in ("v0", "v1", key, "valid"):
            if k not in item:
                seq = item.get("sequence", "?")
                raise DataError(f"{_name(self.dataset)}[{index}] (sequence {seq}): sample has no {k!r}"
                                + (" (test split? it has no ground truth)" if k in (key, "valid") else ""))
        return item

    def sample(self, step: int, slot: int, index: int | None = None) -> dict[str, np.ndarray]:
        """Sample ``slot`` of the batch at ``step`` (dataset ``index``: default from :meth:`indices`)."""
        if index is None:
            index = int(self.indices(step)[slot])
        item = self._item(index)
        key = GT_KEY[self.task]
        v0, v1 = item["v0"], item["v1"]
        self._check_crop(v0.shape[:2], f"[{index}]")
        if self.augment:
            rng = np.random.default_rng([self.seed, _AUG_STREAM, int(step), int(slot)])
            params = sample_params(rng, v0.shape[:2], self.crop_size, self.task, self.augment_config)
        else:
            params = center_crop_params(v0.shape[:2], self.crop_size)
        v0, v1, gt, valid = apply(params, v0, v1, item[key], item["valid"])
        return {"v0": v0, "v1": v1, "valid": valid, key: gt}

    def batch(self, step: int) -> dict[str, np.ndarray]:
        """The batch at ``step`` (deterministic in ``(seed, step)``)."""
        idx = self.indices(step)
        return collate([self.sample(step, slot, int(i)) for slot, i in enumerate(idx)])

    # ------------------------------------------------------------------------------ iteration
    def _pool(self) -> ThreadPoolExecutor:
        if self._closed:
            raise RuntimeError("Loader is closed")
        if self._executor is None:
            self._executor = ThreadPoolExecutor(self.num_threads, thread_name_prefix="ematch-loader")
        return self._executor

    def _prefetched(self, fn, keys: Iterator) -> Iterator[tuple[Any, Any]]:
        """Yield ``(key, fn(key))`` in order, computing up to ``depth`` ahead on the pool."""
        if self.prefetch == 0 and self.num_threads == 1:
            for k in keys:
                if self._closed:
                    raise RuntimeError("Loader is closed")
                yield k, fn(k)
            return
        pool = self._pool()
        depth = max(self.prefetch, self.num_threads)
        pending: deque[tuple[Any, Future]] = deque()
        keys = iter(keys)
        exhausted = False
        try:
            while True:
                while not exhausted and len(pending) < depth:
                    try:
                        k = next(keys)
                    except StopIteration:
                        exhausted = True
                        break
                    pending.append((k, pool.submit(fn, k)))
                if not pending:
                    return
                k, fut = pending.popleft()
                yield k, fut.result()
        finally:
            for _, fut in pending:
                fut.cancel()

    def iterate(self, start_step: int = 0) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        """Yield ``(step, batch)`` for ``step = start_step, start_step + 1, ...`` forever."""

        def steps():
            s = int(start_step)
            while True:
                yield s
                s += 1

        yield from self._prefetched(self.batch, steps())

    def iterate_epoch(self, batch_size: int | None = None, crop_size: tuple[int, int] | None = None
                      ) -> Iterator[dict[str, np.ndarray]]:
        """One pass in dataset order, no augmentation: batches of ``batch_size`` (default the loader's),
        the last one smaller, each with every sample's keys (ground truth only where present) plus
        ``index``. ``crop_size``: optional centred crop (default none: full samples)."""
        bs = int(batch_size or self.batch_size)

        def load(start):
            items = []
            for i in range(start, min(start + bs, self.size)):
                item = dict(self.dataset[i])
                if crop_size is not None:
                    p = center_crop_params(item["v0"].shape[:2], crop_size)
                    for k in ("v0", "v1"):
                        item[k] = resample_image(item[k], p)
                    for k in ("flow", "disparity"):
                        if k in item:
                            item[k], item["valid"] = resample_sparse(item[k], item["valid"], p)
                item["index"] = np.int64(i)
                items.append(item)
            return collate(items)

        for _, b in self._prefetched(load, iter(range(0, self.size, bs))):
            yield b

    # ------------------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Stop the worker threads (pending batches are cancelled); idempotent."""
        self._closed = True
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None

    def __enter__(self) -> "Loader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort; never raise at interpreter exit
        try:
            if self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
        except Exception:
            pass


def _name(dataset) -> str:
    root = getattr(dataset, "root", None)
    return f"{type(dataset).__name__}({root})" if root is not None else type(dataset).__name__
