"""``ematch-jax export --checkpoint DIR --task flow|disparity --height H --width W [--batch B] --out model.jaxexport``:
the network as a ``jax.export`` artefact for CPU and CUDA (:mod:`ematch_jax.io.export`), its config and input
contract in ``model.jaxexport.json``; run it with nothing but ``jax`` and ``numpy``.
"""
from __future__ import annotations

import argparse

from ematch_jax.cli.options import task_help

HELP = "export a checkpoint's network (jax.export, CPU and CUDA) for use without the model code"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, metavar="DIR", help="model directory")
    parser.add_argument("--task", required=True, choices=("flow", "disparity"),
                        help=task_help(("flow", "disparity"), "the head to export"))
    parser.add_argument("--height", required=True, type=int, help="input height (any; padded inside to the stride)")
    parser.add_argument("--width", required=True, type=int, help="input width")
    parser.add_argument("--batch", type=int, default=1, help="batch size of the artefact (default 1)")
    parser.add_argument("--platforms", default="cpu,cuda", help="comma-separated (default cpu,cuda)")
    parser.add_argument("--out", required=True, metavar="FILE", help="the artefact (its contract: FILE.json)")


def run(args) -> int:
    import time

    from ematch_jax.errors import UserFacingError
    from ematch_jax.io.export import export_network, write_exported
    from ematch_jax.io.model_dir import load_model

    if min(args.height, args.width, args.batch) < 1:
        raise UserFacingError(f"--height, --width and --batch must be >= 1, got {args.height}, {args.width}, "
                              f"{args.batch}")
    platforms = tuple(p.strip() for p in args.platforms.split(",") if p.strip())
    bad = [p for p in platforms if p not in ("cpu", "cuda", "rocm", "tpu")]
    if bad or not platforms:
        raise UserFacingError(f"--platforms {args.platforms!r}: expected some of cpu, cuda, rocm, tpu")
    t0 = time.perf_counter()
    model, cfg = load_model(args.checkpoint)  # the plain XLA Ops: what every platform runs
    try:
        exported, contract = export_network(model, cfg, task=args.task, height=args.height, width=args.width,
                                            batch=args.batch, platforms=platforms)
    except ValueError as e:
        raise UserFacingError(f"{args.checkpoint}: {e}") from None
    from ematch_jax.cli import package_version

    out = write_exported(args.out, exported, contract,
                         metadata={"checkpoint": str(args.checkpoint), "ematch_jax": package_version()})
    print(f"export: {args.task} {args.batch}x{args.height}x{args.width} for {', '.join(platforms)} -> {out} "
          f"({out.stat().st_size / 1e6:.1f} MB) in {time.perf_counter() - t0:.1f} s")
    return 0
