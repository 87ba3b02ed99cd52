"""MVSEC metrics as the released EMatch's ``test_mvsec_ematch_{flow,disparity}.py`` compute them: per frame, then
averaged over the frames of a sequence (``np.mean`` of the per-frame values).

Flow (:func:`flow_frame_metrics`), on the centre-cropped maps; outdoor sequences use rows ``0:190`` only:

* ``err = ||f - f_gt||``; dense pixels: ``valid`` and ``err < 400``; sparse pixels: dense ones where the input has
  events (a non-zero cell in ``v0 + v1``);
* ``EPE`` = mean ``err``; ``1PE`` / ``2PE`` / ``3PE`` = % of pixels with ``err > N``; ``outlier`` = % with
  ``err > 3`` and ``err / ||f_gt|| > 0.05``.

The release's script prints the *dense* outlier list as ``Outlier_sparse`` (a bug): here ``sparse.outlier`` is the
sparse value, and the summary also gives what the release prints (``release_prints_outlier_sparse``).

Disparity (:func:`disparity_frame_metrics`), on the valid ground-truth pixels (finite in the release's terms):
``1PE`` = % with ``|d - d_gt| > 1``, ``MAE`` = mean ``|d - d_gt|``, and with ``depth = fB / (d + 1e-7)``
``mean_depth_error`` / ``median_depth_error`` = mean / median of ``|depth - depth_gt|`` [m] (the median is the
lower middle value for an even count, as ``torch.median``).

A frame without pixels to score gives no value for that metric (the release would average a NaN, or a 0 for
disparity); ``frames_scored`` counts the frames that did.
"""
from __future__ import annotations

from typing import Any

import numpy as np

FLOW_KEYS = ("EPE", "1PE", "2PE", "3PE", "outlier")
DISPARITY_KEYS = ("1PE", "MAE", "mean_depth_error", "median_depth_error")
OUTDOOR_ROWS = 190
MAX_FLOW_ERROR = 400.0

CONVENTION = ("per frame: each metric on each sample, then the mean over a sequence's samples (the release's "
              "test scripts); overall = the mean over all samples of all sequences")
DISPARITY_NOTE = ("pixels scored: valid ground truth (round(7 fB / depth) < 255 and the depth present; on outdoor "
                  "recordings also rows above 193, the reader's mask; the release's test script, run on indoor "
                  "recordings only, scores every finite ground-truth pixel, the same set there)")
OUTLIER_NOTE = ("the release's test_mvsec_ematch_flow.py prints the dense outlier list as Outlier_sparse; "
                "sparse.outlier here is the sparse value, release_prints_outlier_sparse what the release prints")


def _nan_dict(keys) -> dict[str, float]:
    return {k: float("nan") for k in keys}


def _flow_on(err: np.ndarray, mag: np.ndarray) -> dict[str, float]:
    if err.size == 0:
        return _nan_dict(FLOW_KEYS)
    out = {"EPE": float(err.mean())}
    for n in (1, 2, 3):
        out[f"{n}PE"] = float((err > n).mean() * 100)
    with np.errstate(divide="ignore", invalid="ignore"):
        out["outlier"] = float(((err > 3.0) & (err / mag > 0.05)).mean() * 100)
    return out


def flow_frame_metrics(pred, gt, valid, events, *, outdoor: bool = False) -> dict[str, dict[str, float]]:
    """One frame's ``{"dense": {...}, "sparse": {...}}`` (keys :data:`FLOW_KEYS`; NaN where no pixel counts).

    ``pred``, ``gt`` ``(H, W, 2)``; ``valid``, ``events`` ``(H, W)`` bool; ``outdoor``: score rows ``0:190`` only.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    valid, events = np.asarray(valid, bool), np.asarray(events, bool)
    if outdoor:
        pred, gt, valid, events = pred[:OUTDOOR_ROWS], gt[:OUTDOOR_ROWS], valid[:OUTDOOR_ROWS], events[:OUTDOOR_ROWS]
    err = np.sqrt(((gt - pred) ** 2).sum(-1))
    mag = np.sqrt((gt ** 2).sum(-1))
    dense = valid & (err < MAX_FLOW_ERROR)
    sparse = dense & events
    return {"dense": _flow_on(err[dense], mag[dense]), "sparse": _flow_on(err[sparse], mag[sparse])}


def disparity_frame_metrics(pred, gt, valid, *, fb: float) -> dict[str, float]:
    """One frame's disparity metrics (keys :data:`DISPARITY_KEYS`; NaN without valid pixels).

    ``pred``, ``gt`` ``(H, W)`` px, ``valid`` ``(H, W)`` bool, ``fb`` the focal length x baseline [px m].
    """
    valid = np.asarray(valid, bool)
    p = np.asarray(pred, np.float64)[valid]
    g = np.asarray(gt, np.float64)[valid]
    if p.size == 0:
        return _nan_dict(DISPARITY_KEYS)
    err = np.abs(p - g)
    derr = np.abs(fb / (p + 1e-7) - fb / (g + 1e-7))
    lower_median = float(np.partition(derr, (derr.size - 1) // 2)[(derr.size - 1) // 2])
    return {"1PE": float((err > 1.0).mean() * 100), "MAE": float(err.mean()),
            "mean_depth_error": float(derr.mean()), "median_depth_error": lower_median}


def _mean(values: list[float]) -> tuple[float | None, int]:
    a = np.asarray(values, np.float64)
    a = a[np.isfinite(a)]
    return (float(a.mean()) if a.size else None), int(a.size)


class MVSECAccumulator:
    """Per-frame MVSEC metrics collected per sequence; :meth:`summary` averages them (see the module docstring)."""

    def __init__(self, task: str):
        if task not in ("flow", "disparity"):
            raise ValueError(f"task must be 'flow' or 'disparity', got {task!r}")
        self.task = task
        self.rows: list[tuple[str, Any, dict]] = []

    def __len__(self) -> int:
        return len(self.rows)

    def add(self, sequence: str, frame: Any, metrics: dict) -> None:
        self.rows.append((sequence, frame, metrics))

    def _report(self, rows: list[dict]) -> dict[str, Any]:
        if self.task == "disparity":
            out: dict[str, Any] = {}
            scored = {}
            for k in DISPARITY_KEYS:
                out[k], scored[k] = _mean([r[k] for r in rows])
            return {**out, "frames": len(rows), "frames_scored": scored}
        out = {"frames": len(rows), "frames_scored": {}}
        for part in ("dense", "sparse"):
            out[part] = {}
            for k in FLOW_KEYS:
                out[part][k], out["frames_scored"][f"{part}.{k}"] = _mean([r[part][k] for r in rows])
        out["release_prints_outlier_sparse"] = out["dense"]["outlier"]
        return out

    def summary(self) -> dict[str, Any]:
        """``{"task", "convention", "overall", "sequences": {name: ...}}`` (+ ``notes`` for flow)."""
        seqs: dict[str, list[dict]] = {}
        for s, _, m in self.rows:
            seqs.setdefault(s, []).append(m)
        out = {"task": self.task, "convention": CONVENTION,
               "overall": self._report([m for _, _, m in self.rows]),
               "sequences": {s: self._report(r) for s, r in seqs.items()}}
        out["columns"] = ({"dense": list(FLOW_KEYS), "sparse": list(FLOW_KEYS)} if self.task == "flow"
                          else list(DISPARITY_KEYS))
        out["notes"] = {"sparse.outlier": OUTLIER_NOTE} if self.task == "flow" else {"pixels": DISPARITY_NOTE}
        return out

    def frames(self) -> list[dict[str, Any]]:
        return [{"sequence": s, "frame": f, **m} for s, f, m in self.rows]


def format_table(summary: dict[str, Any]) -> str:
    """A text table: one row per sequence and the overall row."""
    if summary["task"] == "flow":
        cols = [(p, k) for p in ("dense", "sparse") for k in FLOW_KEYS]
        head = ["sequence"] + [f"{k}{'' if p == 'dense' else '_s'}" for p, k in cols]
        get = [lambda r, p=p, k=k: r[p][k] for p, k in cols]
    else:
        head = ["sequence", "1PE", "MAE", "depth_mean", "depth_median"]
        get = [lambda r, k=k: r[k] for k in DISPARITY_KEYS]
    rows = list(summary["sequences"].items()) + [("overall", summary["overall"])]
    width = max([len(head[0])] + [len(n) for n, _ in rows])
    lines = [f"{head[0]:<{width}}  " + "  ".join(f"{h:>8}" for h in head[1:])]
    lines.append("-" * len(lines[0]))
    for name, r in rows:
        cells = [g(r) for g in get]
        lines.append(f"{name:<{width}}  " + "  ".join(f"{'-':>8}" if c is None else f"{c:8.3f}" for c in cells))
    return "\n".join(lines)
