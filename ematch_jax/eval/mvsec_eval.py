"""The MVSEC evaluation loop: any ``predict_fn(v0, v1)`` on an MVSEC protocol's samples, scored as the release does.

``evaluate_mvsec(predict_fn, dataset)`` runs the predictor over ``dataset`` (``MVSECFlow`` / ``MVSECDisparity``,
:mod:`ematch_jax.data.mvsec`; batched within a sequence by
:func:`~ematch_jax.eval.evaluation.iterate_predictions`) and returns the
:class:`~ematch_jax.eval.mvsec_metrics.MVSECAccumulator` summary plus ``frames_detail``, ``samples``, ``seconds``.
"""
from __future__ import annotations

import time
from typing import Any

from ematch_jax.data.mvsec import is_outdoor
from ematch_jax.eval.mvsec_metrics import MVSECAccumulator, disparity_frame_metrics, flow_frame_metrics


def evaluate_mvsec(predict_fn, dataset, *, batch_size: int = 1, max_samples: int | None = None,
                   progress: bool = False, callback=None) -> dict[str, Any]:
    """Score ``predict_fn`` (``(B, H, W, bins)`` x 2 -> ``(B, H, W, 2)`` flow or ``(B, H, W)`` disparity) on the first
    ``max_samples`` (default all) samples of ``dataset``; ``callback(index, item, pred)`` per sample."""
    from ematch_jax.eval.evaluation import iterate_predictions

    task = dataset.task
    n = len(dataset) if max_samples is None else min(len(dataset), max_samples)
    acc = MVSECAccumulator(task)
    start = time.perf_counter()
    it = iterate_predictions(predict_fn, dataset, task, indices=range(n), batch_size=batch_size)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, total=n, desc=f"eval mvsec {dataset.split}", unit="sample")
    for i, item, pred in it:
        seq = str(item["sequence"])
        if task == "flow":
            m = flow_frame_metrics(pred, item["flow"], item["valid"], item["events"], outdoor=is_outdoor(seq))
        else:
            m = disparity_frame_metrics(pred, item["disparity"], item["valid"], fb=float(item["fb"]))
        acc.add(seq, int(item["index"]), m)
        if callback is not None:
            callback(i, item, pred)
    out = acc.summary()
    out["frames_detail"] = acc.frames()
    out["samples"] = len(acc)
    out["seconds"] = time.perf_counter() - start
    return out
