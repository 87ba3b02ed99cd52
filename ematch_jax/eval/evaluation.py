"""The evaluation loop: any predictor on a DSEC-format split, pooled and per-frame metrics in one pass.

``evaluate(predict_fn, dataset, task)`` takes any callable ``predict_fn(v0, v1) -> pred`` on NumPy batches
(``(B, H, W, bins)`` in; ``(B, H, W, 2)`` flow or ``(B, H, W)`` disparity out), so the network, the zero-flow
and constant-disparity baselines here, and classical methods (``experiments/baselines.py``) are all scored
by the same code. ``dataset`` is anything with ``len`` and integer indexing that yields the reader's item
dicts (``ematch_jax.data.dsec.DSECFlow`` / ``DSECDisparity``): ``v0``, ``v1``, ``valid`` and ``flow`` or
``disparity``, plus ``sequence`` and timestamps.

Samples are read ahead on a background thread (h5 slicing and voxelisation overlap the prediction);
consecutive samples of the same sequence and shape are batched (``batch_size``).
"""
from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from ematch_jax.errors import DataError, UserFacingError
from ematch_jax.eval.metrics import MetricAccumulator

PredictFn = Callable[[np.ndarray, np.ndarray], Any]

GT_KEY = {"flow": "flow", "disparity": "disparity"}
# item keys that identify a frame (whichever the reader provides, in this order of preference)
_ID_KEYS = ("file_index", "index", "t_from_us", "t_us")


def _check_task(task: str) -> None:
    if task not in GT_KEY:
        raise ValueError(f"task must be 'flow' or 'disparity', got {task!r}")


def frame_id(item: dict, fallback: int) -> Any:
    """A JSON-able identifier of a sample: its ``file_index`` / ``index`` / timestamp, else ``fallback``."""
    for k in _ID_KEYS:
        if k in item and item[k] is not None:
            v = item[k]
            return v.item() if isinstance(v, np.generic) or (isinstance(v, np.ndarray) and v.ndim == 0) else v
    return fallback


def _read_ahead(dataset, indices: Sequence[int], prefetch: int) -> Iterator[tuple[int, dict]]:
    """Yield ``(index, dataset[index])`` in order, keeping ``prefetch`` reads in flight on one thread."""
    if prefetch <= 0:
        for i in indices:
            yield i, dataset[i]
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="ematch-eval-read") as pool:
        pending: deque = deque()
        it = iter(indices)
        for i in it:
            pending.append((i, pool.submit(dataset.__getitem__, i)))
            if len(pending) > prefetch:
                break
        while pending:
            i, fut = pending.popleft()
            nxt = next(it, None)
            if nxt is not None:
                pending.append((nxt, pool.submit(dataset.__getitem__, nxt)))
            yield i, fut.result()


def _as_prediction(out: Any, task: str) -> np.ndarray:
    if isinstance(out, dict):
        if task not in out:
            raise UserFacingError(f"the predictor returned keys {sorted(out)}, without {task!r}")
        out = out[task]
    return np.asarray(out)


def iterate_predictions(predict_fn: PredictFn, dataset, task: str, *, indices: Sequence[int] | None = None,
                        batch_size: int = 1, prefetch: int = 2) -> Iterator[tuple[int, dict, np.ndarray]]:
    """Run ``predict_fn`` over ``dataset[indices]``; yields ``(index, item, pred)`` per sample in order.

    Consecutive samples of the same sequence and voxel shape go into one batch of up to ``batch_size``.
    ``pred`` is ``(H, W, 2)`` flow or ``(H, W)`` disparity (NumPy). A prediction of the wrong shape or with
    non-finite values raises :class:`~ematch_jax.errors.UserFacingError` naming the sample.
    """
    _check_task(task)
    indices = list(range(len(dataset))) if indices is None else list(indices)
    batch: list[tuple[int, dict]] = []

    def flush():
        v0 = np.stack([np.asarray(it["v0"], np.float32) for _, it in batch])
        v1 = np.stack([np.asarray(it["v1"], np.float32) for _, it in batch])
        pred = _as_prediction(predict_fn(v0, v1), task)
        b, h, w = v0.shape[:3]
        want = (b, h, w, 2) if task == "flow" else (b, h, w)
        if pred.shape != want:
            raise UserFacingError(f"the predictor returned shape {pred.shape} for input {v0.shape}; expected {want}")
        for k, (i, it) in enumerate(batch):
            if not np.all(np.isfinite(pred[k])):
                raise UserFacingError(
                    f"the prediction for sample {i} ({it.get('sequence', '?')}, id {frame_id(it, i)}) "
                    "contains NaN or infinity")
        return [(i, it, pred[k]) for k, (i, it) in enumerate(batch)]

    for i, item in _read_ahead(dataset, indices, prefetch):
        if batch and (len(batch) >= batch_size or item.get("sequence") != batch[-1][1].get("sequence")
                      or np.shape(item["v0"]) != np.shape(batch[-1][1]["v0"])):
            yield from flush()
            batch = []
        batch.append((i, item))
    if batch:
        yield from flush()


def evaluate(predict_fn: PredictFn, dataset, task: str, *, batch_size: int = 1, max_samples: int | None = None,
             progress: bool = True, prefetch: int = 2,
             callback: Callable[[int, dict, np.ndarray], None] | None = None,
             warp_score: bool = False) -> dict[str, Any]:
    """Score ``predict_fn`` on every sample of ``dataset`` (or its first ``max_samples``) for ``task``.

    Returns the :meth:`~ematch_jax.eval.metrics.MetricAccumulator.summary` (``overall`` and ``sequences``, each with
    ``pooled`` and ``per_frame`` metrics, ``frames``, ``valid_pixels``), plus ``frames_detail`` (one record per
    sample), ``samples`` and ``seconds``. ``callback(index, item, pred)`` is called per sample (pictures, files).
    A dataset without ground truth for ``task`` (e.g. DSEC's test split) raises :class:`DataError`.
    ``warp_score=True`` (flow, a DSEC-format reader) also scores each prediction without ground truth, by the
    flow-warp loss of Stoffregen et al. (:mod:`ematch_jax.eval.warp_score`; it re-reads each sample's reference
    window of events): ``overall`` and each sequence get ``flow_warp_score`` (mean, median, ...), each
    ``frames_detail`` record its score, and ``result["flow_warp_score"]`` the definition.
    """
    _check_task(task)
    n = len(dataset)
    if n == 0:
        raise DataError(f"{_describe(dataset)}: no samples to evaluate")
    if max_samples is not None:
        if max_samples < 1:
            raise ValueError(f"max_samples must be >= 1, got {max_samples}")
        n = min(n, max_samples)
    acc = MetricAccumulator(task)
    key = GT_KEY[task]
    gt_fn = getattr(dataset, "ground_truth", None)
    if callable(gt_fn) and not gt_fn(0):  # fail before any inference (e.g. DSEC's test split)
        raise DataError(f"{_describe(dataset)}: no {key} ground truth (the test split of real DSEC has none; "
                        "evaluate 'val' instead)")
    scorer = None
    if warp_score and task == "flow":
        from ematch_jax.eval.warp_score import WarpScoreCollector, can_score

        if not can_score(dataset):
            raise UserFacingError(f"{_describe(dataset)}: the flow-warp score needs the raw events of each sample "
                                  "(a DSEC-format reader); evaluate without it")
        scorer = WarpScoreCollector(dataset)
    bar = None
    if progress:
        from tqdm import tqdm

        # the first forward pass compiles (minutes cold for the paper model): say so rather than sit at 0/N
        bar = tqdm(total=n, desc=f"eval {task} [compiling]", unit="sample", dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        for i, item, pred in iterate_predictions(predict_fn, dataset, task, indices=range(n), batch_size=batch_size,
                                                 prefetch=prefetch):
            if key not in item or item[key] is None:
                raise DataError(f"{_describe(dataset)}: sample {i} has no {key} ground truth "
                                "(the test split of real DSEC has none; evaluate 'val' instead)")
            gt = np.asarray(item[key])
            valid = item.get("valid")
            acc.add(pred, gt, None if valid is None else np.asarray(valid, bool),
                    sequences=str(item.get("sequence", "")), ids=[frame_id(item, i)])
            if scorer is not None:
                scorer.add(i, item, pred)
            if callback is not None:
                callback(i, item, pred)
            if bar is not None:
                if bar.n == 0:
                    bar.set_description_str(f"eval {task}", refresh=False)
                bar.update(1)
                first = acc.columns[0]
                value = acc.pooled()[first]
                if value is not None:
                    bar.set_postfix({first: f"{value:.3f}"}, refresh=False)
    finally:
        if scorer is not None:
            scorer.close()
        if bar is not None:
            bar.close()
    seconds = time.perf_counter() - t0
    out = acc.summary()
    out["frames_detail"] = acc.frames()
    if scorer is not None:
        scorer.attach(out)
    out["samples"] = len(acc)
    out["seconds"] = seconds
    return out


def _describe(dataset) -> str:
    root = getattr(dataset, "root", None)
    split = getattr(dataset, "split", None)
    if root is not None:
        return f"{root} (split {split})" if split else str(root)
    return type(dataset).__name__


# --------------------------------------------------------------------------------------------------
# predictors


def zero_flow_predictor() -> PredictFn:
    """Baseline: zero flow, ``(B, H, W, 2)``."""

    def predict(v0: np.ndarray, v1: np.ndarray) -> np.ndarray:
        return np.zeros(v0.shape[:3] + (2,), np.float32)

    return predict


def constant_disparity_predictor(value: float) -> PredictFn:
    """Baseline: the same disparity ``value`` (px) everywhere, ``(B, H, W)``."""
    value = float(value)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"constant disparity must be finite and >= 0, got {value}")

    def predict(v0: np.ndarray, v1: np.ndarray) -> np.ndarray:
        return np.full(v0.shape[:3], value, np.float32)

    return predict


def best_constant_disparity(dataset, *, max_samples: int | None = None, progress: bool = False) -> float:
    """The constant disparity minimising MAE on ``dataset``: the median of all valid ground-truth pixels.

    Exact for DSEC ground truth, which is quantised to 1/256 px: values are counted in a histogram of
    1/256 px bins (memory independent of the split's size) and the lower median of those codes is returned.
    Uses ``dataset.ground_truth(i)`` (``(disparity, valid)``) when the reader offers it, so no voxels are built.
    """
    n = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    counts = np.zeros(1 << 16, np.int64)
    gt_only = getattr(dataset, "ground_truth", None)
    it = range(n)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="median disparity", unit="sample")
    for i in it:
        if callable(gt_only):
            got = gt_only(i)
            disp, valid = (got["disparity"], got.get("valid")) if isinstance(got, dict) else got
        else:
            item = dataset[i]
            if "disparity" not in item:
                raise DataError(f"{_describe(dataset)}: sample {i} has no disparity ground truth")
            disp, valid = item["disparity"], item.get("valid")
        disp = np.asarray(disp, np.float64)
        mask = disp > 0 if valid is None else np.asarray(valid, bool)
        codes = np.clip(np.round(disp[mask] * 256.0), 0, (1 << 16) - 1).astype(np.int64)
        counts += np.bincount(codes, minlength=1 << 16)
    total = int(counts.sum())
    if total == 0:
        raise DataError(f"{_describe(dataset)}: no valid disparity ground truth to take a median of")
    code = int(np.searchsorted(np.cumsum(counts), (total + 1) // 2))
    return code / 256.0


def checkpoint_predictor(checkpoint, task: str, *, x64: bool = False, ops=None) -> tuple[PredictFn, Any]:
    """``(predict_fn, predictor)`` for a model directory: ``predict_fn(v0, v1)`` runs full-resolution inference
    (``ematch_jax.eval.predictor.Predictor``, jit-cached per shape, padded to multiples of 32 and cropped back)."""
    from ematch_jax.eval.predictor import Predictor

    predictor = Predictor.from_checkpoint(checkpoint, x64=x64, ops=ops)

    def predict(v0: np.ndarray, v1: np.ndarray):
        return _as_prediction(predictor(v0, v1, task=task), task)

    return predict, predictor
