"""``ematch-jax predict`` on DSEC-format sequences and on raw event files (the arguments are declared in
``ematch_jax/cli/predict.py``, which dispatches here).

MVSEC folders (detected) take ``--split dt1|dt4|split1|split3`` (the protocol's test samples and crop; ``--frames
A:B`` picks samples of ``--sequence``), ids are image / depth frame numbers, and there is no flow-warp score.

DSEC mode, ``--data DIR --split NAME [--sequence SEQ] --out DIR``: one prediction per ground-truth
timestamp (train / val) or per row of the test CSV (test), written as

- ``OUT/<sequence>/<id>.npz``: ``flow (H, W, 2)`` or ``disparity (H, W)`` float32, ``file_index`` (the test
  CSV's, else -1), ``index`` (position in the sequence), the timestamps (``t_from_us``, ``t_to_us`` for flow,
  ``t_us`` for disparity), ``sequence``; with ``--all-predictions`` also ``preds`` ``(N, H, W, 2)`` / ``(N, H, W)``;
- ``OUT/<sequence>/<id>.png``: the input voxels beside the prediction (flow colour wheel / disparity colour
  map with its scale in px) and, where there is ground truth, the ground truth and the error;
- ``OUT/<sequence>/predictions.json``: the list of samples written.

``<id>`` is ``%06d`` of the ``file_index`` where the split has one (test), else of the sample's index.
``--max-samples N`` (if given) stops after N samples per sequence, ``--no-pictures`` skips the PNGs.

Raw mode, ``--events-h5 FILE --t0 US --t1 US --out DIR``: for your own recordings in DSEC's events.h5
format. Voxels of ``[t0, t1)`` (microseconds on the ground-truth clock, i.e. with ``t_offset`` added);
flow: the target window ``[--t0-target, --t1-target)``, by default the next window of the same length
``[t1, 2 t1 - t0)`` (DSEC's convention: flow from ``t1`` to ``t1 + (t1 - t0)``); disparity: the same window
of ``--events-h5-right``. Rectification: ``--rectify-map`` for the first file, otherwise a ``rectify_map.h5``
beside an events file is used when present (DSEC's layout), else the raw pixel coordinates. Writes
``OUT/prediction.npz`` (prediction, ``v0``, ``v1``, windows, event counts) and ``OUT/prediction.png``.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from ematch_jax.io.model_dir import resolve_model_dir

import numpy as np

from ematch_jax.cli.options import ops_from_args
from ematch_jax.io.files import write_json_atomic
from ematch_jax.errors import DataError, UserFacingError

_TS_KEYS = ("t_from_us", "t_to_us", "t_us")


def _load_predictor(args):
    from ematch_jax.eval.predictor import Predictor

    predictor = Predictor.from_checkpoint(args.checkpoint, x64=bool(getattr(args, "x64", False)), ops=ops_from_args(args))
    if args.task not in predictor.tasks:
        raise UserFacingError(
            f"{args.checkpoint}: this model has no {args.task!r} head (its tasks: {', '.join(predictor.tasks)})")
    return predictor


def _write_npz(path: Path, **arrays) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def _write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj)


def _scalar(x):
    if isinstance(x, np.ndarray) and x.ndim == 0:
        x = x.item()
    if isinstance(x, np.generic):
        x = x.item()
    return x


# --------------------------------------------------------------------------------------------------
# DSEC-format sequences


def _open_dataset(task: str, root, split: str, sequences, bins: int):
    from ematch_jax.data import dsec

    cls = dsec.dataset_class(task)
    return cls(root, split, sequences=sequences, bins=bins)


def run_dsec(args) -> int:
    """Predictions (``.npz`` + pictures) for every sample of one sequence (or all) of a DSEC-format split."""
    from ematch_jax.eval.evaluation import _read_ahead
    from ematch_jax.eval.viz import sample_panel

    t_start = time.perf_counter()
    root = Path(args.data)
    if not root.is_dir():
        raise DataError(f"{root}: data directory not found")
    from ematch_jax.data import mvsec

    is_mvsec = mvsec.is_mvsec_folder(root)
    if is_mvsec:
        if args.split not in mvsec.SPLITS or mvsec.SPLITS[args.split][0] != args.task:
            ok = [k for k, v in mvsec.SPLITS.items() if v[0] == args.task]
            raise UserFacingError(f"{root} is an MVSEC folder: --split must be one of {', '.join(ok)} for --task "
                                  f"{args.task}" + (f", got {args.split!r}" if args.split else ""))
    elif getattr(args, "frames", None):
        raise UserFacingError("--frames is an MVSEC option")
    out_dir = Path(args.out)
    if out_dir.suffix == ".npz":
        raise UserFacingError(f"--out {out_dir}: with --data, --out is a folder (one .npz per sample)")
    predictor = _load_predictor(args)
    sequences = [args.sequence] if getattr(args, "sequence", None) else None
    if is_mvsec:  # the protocol's test samples (its crop), or --frames of --sequence
        dataset = mvsec.open_split(root, args.split, "test", sequences=sequences,
                                   frames=mvsec.parse_frames(getattr(args, "frames", None)), bins=predictor.cfg.bins)
    else:
        dataset = _open_dataset(args.task, root, args.split, sequences, predictor.cfg.bins)
    if len(dataset) == 0:
        what = f"sequence {args.sequence!r}" if sequences else "any sequence"
        raise DataError(f"{root}: no {args.task} samples for {what} in split {args.split!r}")
    max_per_seq = getattr(args, "max_samples", None)
    pictures = not getattr(args, "no_pictures", False)
    all_preds = bool(getattr(args, "all_predictions", False))

    # choose the samples (all, or the first max_per_seq of each sequence) from cheap metadata where possible
    indices = list(range(len(dataset)))
    if max_per_seq is not None:
        seq_of = getattr(dataset, "sequence_of", None)
        counts: dict[str, int] = {}
        chosen = []
        for i in indices:
            s = str(seq_of(i)) if callable(seq_of) else None
            if s is None:
                chosen = indices
                break
            if counts.get(s, 0) < max_per_seq:
                counts[s] = counts.get(s, 0) + 1
                chosen.append(i)
        indices = chosen

    from tqdm import tqdm

    written: dict[str, list[dict]] = {}
    per_seq_count: dict[str, int] = {}
    bar = tqdm(total=len(indices), desc=f"predict {args.task} [compiling]", unit="sample", dynamic_ncols=True,
               disable=bool(getattr(args, "no_progress", False)))  # the first forward pass compiles
    try:
        for i, item in _read_ahead(dataset, indices, prefetch=2):
            seq = str(item.get("sequence", "sequence"))
            if max_per_seq is not None and per_seq_count.get(seq, 0) >= max_per_seq:
                bar.update(1)
                continue
            per_seq_count[seq] = per_seq_count.get(seq, 0) + 1
            v0 = np.asarray(item["v0"], np.float32)[None]
            v1 = np.asarray(item["v1"], np.float32)[None]
            try:
                res = predictor(v0, v1, task=args.task, all_predictions=all_preds)
            except DataError as e:
                raise DataError(f"{root} {seq} sample {i}: {e}") from None
            pred = np.asarray(res[args.task])[0]
            bar.set_description_str(f"predict {args.task}", refresh=False)  # compiled
            if not np.all(np.isfinite(pred)):
                raise UserFacingError(f"{args.checkpoint}: non-finite prediction for {seq} sample {i}")
            file_index = int(_scalar(item["file_index"])) if item.get("file_index") is not None else -1
            index = int(_scalar(item.get("index", i)))
            name = f"{file_index if file_index >= 0 else index:06d}"
            arrays: dict[str, Any] = {
                args.task: pred.astype(np.float32),
                "file_index": np.int64(file_index),
                "index": np.int64(index),
                "sequence": np.str_(seq),
            }
            record: dict[str, Any] = {"file": f"{name}.npz", "index": index, "file_index": file_index}
            for k in _TS_KEYS:
                if item.get(k) is not None:
                    arrays[k] = np.int64(_scalar(item[k]))
                    record[k] = int(_scalar(item[k]))
            if all_preds:
                arrays["preds"] = np.asarray(res["preds"])[:, 0].astype(np.float32)
            if args.task == "flow" and not is_mvsec:  # a quality score without ground truth (test split, own data)
                from ematch_jax.eval.warp_score import json_score, sample_flow_warp_score

                score = sample_flow_warp_score(dataset, i, pred)
                arrays["flow_warp_score"] = np.float64(score)
                record["flow_warp_score"] = json_score(score)
            _write_npz(out_dir / seq / f"{name}.npz", **arrays)
            if pictures:
                gt = item.get(args.task)
                ts = ", ".join(f"{k}={record[k]}" for k in _TS_KEYS if k in record)
                sample_panel(out_dir / seq / f"{name}.png", args.task, item["v0"], item["v1"], pred=pred, gt=gt,
                             valid=item.get("valid") if gt is not None else None,
                             title=f"{seq} {name} ({ts})" if ts else f"{seq} {name}")
                record["picture"] = f"{name}.png"
            written.setdefault(seq, []).append(record)
            bar.update(1)
    finally:
        bar.close()
    for seq, records in written.items():
        doc = {"checkpoint": str(resolve_model_dir(args.checkpoint).resolve()), "checkpoint_parameters": predictor.fingerprint(),
               "data": str(root.resolve()), "split": args.split, "sequence": seq, "task": args.task,
               "samples": records}
        if args.task == "flow" and not is_mvsec:
            from ematch_jax.eval.warp_score import DEFINITION, summarize_scores

            doc["flow_warp_score"] = {**summarize_scores([r["flow_warp_score"] for r in records]),
                                      "definition": DEFINITION}
        _write_json(out_dir / seq / "predictions.json", doc)
    n = sum(len(r) for r in written.values())
    print(f"predict: {n} sample(s) of {len(written)} sequence(s) -> {out_dir} in {time.perf_counter() - t_start:.1f} s")
    return 0


# --------------------------------------------------------------------------------------------------
# raw events


def _events_arrays(ev) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x, y, t, p)`` NumPy arrays from what ``read_events`` returns (dict, tuple, record or (N, 4) array)."""
    if isinstance(ev, dict):
        return tuple(np.asarray(ev[k]) for k in ("x", "y", "t", "p"))  # type: ignore[return-value]
    if isinstance(ev, np.ndarray) and ev.dtype.names:
        return tuple(np.asarray(ev[k]) for k in ("x", "y", "t", "p"))  # type: ignore[return-value]
    if isinstance(ev, np.ndarray) and ev.ndim == 2 and ev.shape[1] == 4:
        return ev[:, 0], ev[:, 1], ev[:, 2], ev[:, 3]
    if hasattr(ev, "x") and hasattr(ev, "p"):
        return tuple(np.asarray(getattr(ev, k)) for k in ("x", "y", "t", "p"))  # type: ignore[return-value]
    x, y, t, p = ev
    return np.asarray(x), np.asarray(y), np.asarray(t), np.asarray(p)


def _rectify_map_for(events_h5: Path, explicit, height: int, width: int):
    """The rectify map to use for ``events_h5``: ``explicit`` if given, else ``rectify_map.h5`` beside it."""
    from ematch_jax.data.dsec import read_rectify_map

    path = Path(explicit) if explicit else events_h5.parent / "rectify_map.h5"
    if not explicit and not path.is_file():
        return None, None
    rmap = np.asarray(read_rectify_map(path))
    if rmap.ndim != 3 or rmap.shape[-1] != 2:
        raise DataError(f"{path}: rectify_map has shape {rmap.shape}, expected (H, W, 2)")
    if rmap.shape[:2] != (height, width):
        raise DataError(f"{path}: rectify_map is {rmap.shape[0]}x{rmap.shape[1]} but --height/--width say "
                        f"{height}x{width}")
    return rmap, path


def _window_events(events_h5: Path, t0: int, t1: int, rmap, height: int, width: int) -> dict[str, np.ndarray]:
    """Events of ``events_h5`` in ``[t0, t1)`` inside the ``height x width`` frame, as a dict ``x, y, t, p``."""
    from ematch_jax.data.dsec import read_events

    x, y, t, p = _events_arrays(read_events(events_h5, t0, t1, rectify_map=rmap))
    x = x.astype(np.float32)
    y = y.astype(np.float32)
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)  # DATA.md: [0, W) x [0, H)
    if not inside.any():
        raise DataError(f"{events_h5}: no events inside the {height}x{width} frame in [{t0}, {t1}) us")
    return {"x": x[inside], "y": y[inside], "t": t[inside].astype(np.int64), "p": p[inside]}


def _voxels(events: dict, capacity: int, bins: int, height: int, width: int, where: str) -> np.ndarray:
    """Voxel grid ``(H, W, bins)`` of one window padded to ``capacity`` (one compiled program for both windows)."""
    from ematch_jax.data.voxel import pad_events, voxel_grid

    pe = pad_events(events, capacity)
    vox = np.asarray(voxel_grid(pe["x"], pe["y"], pe["t"], pe["p"], bins=bins, height=height, width=width,
                                valid=pe["valid"]), np.float32)
    if vox.shape != (height, width, bins) or not np.all(np.isfinite(vox)):
        raise DataError(f"{where}: voxelisation gave shape {vox.shape} or non-finite values")
    return vox


def run_events(args) -> int:
    """One prediction from raw events.h5 windows (see the module docstring)."""
    from ematch_jax.eval.viz import sample_panel

    t_start = time.perf_counter()
    left = Path(args.events_h5)
    if not left.is_file():
        raise DataError(f"{left}: events file not found")
    if args.t0 is None or args.t1 is None:
        raise UserFacingError("--events-h5 needs the window: --t0 US --t1 US")
    if args.t1 <= args.t0:
        raise UserFacingError(f"--t1 ({args.t1}) must be after --t0 ({args.t0})")
    height = args.height if args.height is not None else 480
    width = args.width if args.width is not None else 640
    if height < 1 or width < 1:
        raise UserFacingError(f"--height and --width must be positive, got {height}x{width}")
    t0_tgt, t1_tgt = getattr(args, "t0_target", None), getattr(args, "t1_target", None)
    right_arg = getattr(args, "events_h5_right", None)
    if args.task == "flow":
        if right_arg:
            raise UserFacingError("--events-h5-right is for --task disparity; flow uses --t0-target/--t1-target")
        if (t0_tgt is None) != (t1_tgt is None):
            raise UserFacingError("give both --t0-target and --t1-target, or neither (default: the next window)")
        if t0_tgt is None:
            t0_tgt, t1_tgt = args.t1, 2 * args.t1 - args.t0
        if t1_tgt <= t0_tgt:
            raise UserFacingError(f"--t1-target ({t1_tgt}) must be after --t0-target ({t0_tgt})")
        second, w1 = left, (t0_tgt, t1_tgt)
    else:
        if t0_tgt is not None or t1_tgt is not None:
            raise UserFacingError("--t0-target/--t1-target are for --task flow; disparity uses --events-h5-right")
        if not right_arg:
            raise UserFacingError("--task disparity needs the right camera: --events-h5-right FILE")
        second = Path(right_arg)
        if not second.is_file():
            raise DataError(f"{second}: events file not found")
        w1 = (args.t0, args.t1)
    out_dir = Path(args.out)
    if out_dir.suffix == ".npz":
        raise UserFacingError(f"--out {out_dir}: with --events-h5, --out is a folder (prediction.npz, prediction.png)")

    predictor = _load_predictor(args)
    bins = predictor.cfg.bins
    rmap0, rpath0 = _rectify_map_for(left, getattr(args, "rectify_map", None), height, width)
    if second == left:
        rmap1, rpath1 = rmap0, rpath0
    else:
        rmap1, rpath1 = _rectify_map_for(second, None, height, width)
    for f, rp in ((left, rpath0),) + (((second, rpath1),) if second != left else ()):
        print(f"predict: {f}: " + (f"rectified with {rp}" if rp else "no rectify map (raw pixel coordinates)"))

    from ematch_jax.data.voxel import capacity_bucket

    e0 = _window_events(left, args.t0, args.t1, rmap0, height, width)
    e1 = _window_events(second, w1[0], w1[1], rmap1, height, width)
    n0, n1 = len(e0["x"]), len(e1["x"])
    cap = capacity_bucket(max(n0, n1))
    v0 = _voxels(e0, cap, bins, height, width, f"{left} [{args.t0}, {args.t1})")
    v1 = _voxels(e1, cap, bins, height, width, f"{second} [{w1[0]}, {w1[1]})")
    res = predictor(v0[None], v1[None], task=args.task, all_predictions=bool(getattr(args, "all_predictions", False)))
    pred = np.asarray(res[args.task])[0].astype(np.float32)
    if not np.all(np.isfinite(pred)):
        raise UserFacingError(f"{args.checkpoint}: the prediction contains NaN or infinity")
    arrays: dict[str, Any] = {
        args.task: pred, "v0": v0, "v1": v1,
        "window0_us": np.array([args.t0, args.t1], np.int64), "window1_us": np.array(w1, np.int64),
        "num_events": np.array([n0, n1], np.int64),
    }
    if "preds" in res:
        arrays["preds"] = np.asarray(res["preds"])[:, 0].astype(np.float32)
    _write_npz(out_dir / "prediction.npz", **arrays)
    if args.task == "flow":
        title = f"flow from {args.t1} to {w1[1]} us ({n0} + {n1} events)"
    else:
        title = f"disparity at {args.t1} us ({n0} left + {n1} right events)"
    sample_panel(out_dir / "prediction.png", args.task, v0, v1, pred=pred, title=title)
    print(f"predict: {args.task} {height}x{width} -> {out_dir / 'prediction.npz'}, {out_dir / 'prediction.png'} "
          f"in {time.perf_counter() - t_start:.1f} s")
    return 0
