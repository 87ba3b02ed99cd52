"""``ematch-jax eval``: score a model directory (or a baseline) on a DSEC-format split.

Full-resolution inference (no crop), a progress bar, a table in the paper's column order
(flow: EPE 1PE 2PE 3PE AE; disparity: MAE 1PE 2PE RMSE), and a JSON file with the overall and
per-sequence numbers in both conventions (pooled over pixels, averaged per frame), one record per frame,
and what was evaluated. For flow, also the flow-warp score of each prediction (Stoffregen et al., ECCV 2020;
needs no ground truth, > 1 = the flow sharpens the events, zero flow = 1; :mod:`ematch_jax.eval.warp_score`):
``overall.flow_warp_score`` and ``sequences.<name>.flow_warp_score`` (``mean``, ``median``, ``frames``,
``frames_scored``, ``fraction_above_1``), ``frames[k].flow_warp_score``, and its definition under the top-level
``flow_warp_score``; ``--no-warp-score`` skips it.
"""
from __future__ import annotations

import argparse

from ematch_jax.cli.options import add_ops_argument, ops_from_args, task_help
from ematch_jax.io.files import write_json_atomic


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", metavar="DIR",
                   help="model directory (import-official output or a training export)")
    p.add_argument("--baseline", choices=("zero-flow", "constant-disparity"),
                   help="evaluate a baseline instead of a checkpoint")
    p.add_argument("--constant", type=float, metavar="PX",
                   help="value of --baseline constant-disparity (default: median of the train split's ground truth)")
    p.add_argument("--data", required=True, metavar="DIR", help="DSEC-format root (real or synthetic)")
    p.add_argument("--split", default="val", help="train, val or test (test only where ground truth exists; default val)")
    p.add_argument("--task", required=True, choices=("flow", "disparity"),
                   help=task_help(("flow", "disparity"), "what to evaluate"))
    p.add_argument("--out", required=True, metavar="JSON", help="where to write the metrics (JSON)")
    p.add_argument("--sequences", nargs="+", metavar="SEQ", help="only these sequences")
    p.add_argument("--max-samples", type=int, metavar="N", help="only the first N samples (smoke runs)")
    p.add_argument("--batch-size", type=int, default=1, help="samples per forward pass (default 1)")
    p.add_argument("--bins", type=int, help="voxel bins (default: the checkpoint's, else 15)")
    p.add_argument("--cache-dir", metavar="DIR", help="voxel cache written by cache-voxels")
    p.add_argument("--pictures", metavar="DIR",
                   help="also draw voxels / prediction / ground truth / error panels into DIR")
    p.add_argument("--pictures-per-sequence", type=int, default=2, metavar="N",
                   help="panels per sequence with --pictures (default 2)")
    p.add_argument("--x64", action="store_true", help="run the network in float64")
    add_ops_argument(p)
    p.add_argument("--no-warp-score", action="store_true",
                   help="flow: skip the ground-truth-free flow-warp score (it re-reads each sample's events)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import datetime
    from pathlib import Path

    from ematch_jax import __version__
    from ematch_jax.errors import UserFacingError
    from ematch_jax.eval.evaluation import (
        best_constant_disparity,
        checkpoint_predictor,
        constant_disparity_predictor,
        evaluate,
        frame_id,
        zero_flow_predictor,
    )
    from ematch_jax.eval.metrics import format_table

    if (args.checkpoint is None) == (args.baseline is None):
        raise UserFacingError("give exactly one of --checkpoint DIR or --baseline NAME")
    if args.baseline == "zero-flow" and args.task != "flow":
        raise UserFacingError("--baseline zero-flow needs --task flow")
    if args.baseline == "constant-disparity" and args.task != "disparity":
        raise UserFacingError("--baseline constant-disparity needs --task disparity")
    if args.batch_size < 1:
        raise UserFacingError(f"--batch-size must be >= 1, got {args.batch_size}")
    if args.max_samples is not None and args.max_samples < 1:
        raise UserFacingError(f"--max-samples must be >= 1, got {args.max_samples}")
    data = Path(args.data)
    if not data.is_dir():
        raise UserFacingError(f"{data}: data directory not found")

    bins = args.bins
    model_info = {}
    if args.checkpoint is not None:
        from ematch_jax.io.model_dir import read_config, resolve_model_dir

        cfg, _ = read_config(args.checkpoint)
        if args.task not in cfg.tasks:
            raise UserFacingError(f"{args.checkpoint}: the model has no {args.task} head (tasks: {', '.join(cfg.tasks)})")
        if bins is not None and bins != cfg.bins:
            raise UserFacingError(f"--bins {bins} but {args.checkpoint} was trained with {cfg.bins} bins")
        bins = cfg.bins
        model_info = {"tasks": list(cfg.tasks), "compat": getattr(cfg, "compat", None), "bins": cfg.bins}
    bins = bins or 15

    dataset = _open(args.task, data, args.split, args.sequences, bins, args.cache_dir)
    if len(dataset) == 0:
        raise UserFacingError(f"{data}: no {args.task} samples in split {args.split!r}"
                              + (f" for sequences {args.sequences}" if args.sequences else ""))

    if args.checkpoint is not None:
        predict_fn, predictor = checkpoint_predictor(args.checkpoint, args.task, x64=args.x64, ops=ops_from_args(args))
        what = {"checkpoint": str(resolve_model_dir(args.checkpoint).resolve()), **model_info, "ops": predictor.model.ops.describe()}
    elif args.baseline == "zero-flow":
        predict_fn = zero_flow_predictor()
        what = {"baseline": "zero-flow"}
    else:
        value = args.constant
        source = "--constant"
        if value is None:
            train = _open("disparity", data, "train", None, bins, args.cache_dir)
            value = best_constant_disparity(train, progress=not args.no_progress)
            source = "median of the train split's valid ground truth"
        predict_fn = constant_disparity_predictor(value)
        what = {"baseline": "constant-disparity", "constant_px": value, "constant_from": source}

    callback = None
    if args.pictures:
        from ematch_jax.eval.viz import sample_panel

        drawn: dict[str, int] = {}
        gt_key = args.task

        def callback(i, item, pred):
            seq = str(item.get("sequence", ""))
            if drawn.get(seq, 0) >= args.pictures_per_sequence:
                return
            drawn[seq] = drawn.get(seq, 0) + 1
            fid = frame_id(item, i)
            sample_panel(Path(args.pictures) / seq / f"{fid}.png", args.task, item["v0"], item["v1"], pred=pred,
                         gt=item.get(gt_key), valid=item.get("valid"), title=f"{seq} {fid}")

    result = evaluate(predict_fn, dataset, args.task, batch_size=args.batch_size, max_samples=args.max_samples,
                      progress=not args.no_progress, callback=callback,
                      warp_score=args.task == "flow" and not args.no_warp_score)

    print(format_table(result, "pooled"))
    print()
    print(format_table(result, "per_frame"))
    if "flow_warp_score" in result:
        print()
        print(_warp_score_table(result))
    report = {
        "evaluated": {
            **what,
            "data": str(data.resolve()),
            "split": args.split,
            "task": args.task,
            "sequences": sorted(result["sequences"]),
            "samples": result["samples"],
            "samples_in_split": len(dataset),
            "max_samples": args.max_samples,
            "bins": bins,
            "x64": bool(args.x64),
            "resolution": "full (no crop)",
            "ematch_jax_version": __version__,
            "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "seconds": round(result["seconds"], 3),
        },
        **{k: result[k] for k in ("task", "columns", "convention", "overall", "sequences")},
        **({"flow_warp_score": result["flow_warp_score"]} if "flow_warp_score" in result else {}),
        "frames": result["frames_detail"],
    }
    out = write_json_atomic(args.out, report)
    print(f"wrote {out}")
    return 0


def _warp_score_table(result) -> str:
    """Per-sequence and overall mean flow-warp score beside the pooled EPE."""
    rows = list(result["sequences"].items()) + [("overall", result["overall"])]
    width = max([len("sequence")] + [len(n) for n, _ in rows])
    head = f"{'sequence':<{width}}  {'EPE':>7}  {'warp':>7}  {'>1':>6}"
    lines = ["[flow-warp score: var(warped) / var(unwarped), > 1 sharpens, zero flow = 1; no ground truth used]",
             head, "-" * len(head)]
    for name, r in rows:
        epe, ws = r["pooled"].get("EPE"), r.get("flow_warp_score", {})
        cells = [f"{'-':>7}" if epe is None else f"{epe:7.3f}",
                 f"{'-':>7}" if ws.get("mean") is None else f"{ws['mean']:7.3f}",
                 f"{'-':>6}" if ws.get("fraction_above_1") is None else f"{100 * ws['fraction_above_1']:5.0f}%"]
        if name == "overall":
            lines.append("-" * len(head))
        lines.append(f"{name:<{width}}  " + "  ".join(cells))
    return "\n".join(lines)


def _open(task, root, split, sequences, bins, cache_dir):
    from ematch_jax.data.dsec import dataset_class

    cls = dataset_class(task)
    kwargs = {"sequences": list(sequences) if sequences else None, "bins": bins}
    if cache_dir:
        kwargs["cache_dir"] = cache_dir
    return cls(root, split, **kwargs)
