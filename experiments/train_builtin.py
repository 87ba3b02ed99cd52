"""How is the shipped builtin:synthetic-tiny model made (retrains it from nothing on a CPU)?

Train the package's built-in model (``--checkpoint builtin:synthetic-tiny``) from nothing, on a CPU.

Every step is one of the CLI's own commands, run in-process and recorded in the model's config:

1. ``ematch-jax synth --ranges absolute``: DSEC-like synthetic data at 240x320, seed 0, with the ranges of real
   rigs in absolute pixels (synth version 3: object disparities 2-90 px, background 0.5-20 px; flow from still
   cameras and sub-pixel drift to 30+ px per 100 ms; :class:`~ematch_jax.synth.scene.SceneStatistics`);
2. ``ematch-jax cache-voxels``: its voxel grids;
3. ``ematch-jax train --recipe synthetic-cpu``: the tiny unified model;
4. the held-out real-structure benchmark (:mod:`ematch_jax.eval.heldout`, the same absolute ranges): the model
   beside zero flow, the best constant disparity and OpenCV's DIS, Farneback and SGBM, overall and per range
   bucket (disparity 0-10 / 10-30 / 30-90 px, flow 0-2 / 2-10 / 10-40 px);
5. with ``--install``, the model directory is written to ``ematch_jax/builtin/synthetic-tiny`` with the
   commands, the seeds, the measured seconds and the held-out metrics in its ``config.json``.

    python experiments/train_builtin.py --out runs/builtin --install

Rerunning with the same ``--out`` resumes (data and cache kept, training resumed from its last checkpoint, every
``ckpt_every`` = 100 steps, or skipped when done), so the run may be stopped and restarted at will. With the same
commands, the same ops and the same kind of CPU the parameters come out bit for bit the same. Its budget is
2 hours on 2 cores; the shipped model's ``config.json`` records the seconds of each step (``builtin.seconds``).
``--steps N`` trains longer or shorter; ``--set KEY=VALUE`` (repeatable) passes a training override,
e.g. ``--set model.<field>=...`` for a slightly larger configuration (the package data must stay under 5 MB;
``install`` says the size).
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path


NAME = "synthetic-tiny"
DATA = dict(sequences=36, val_sequences=4, height=240, width=320, duration_s=2.0, seed=0, ranges="absolute")


def _cli(argv: list[str]) -> None:
    from ematch_jax.cli import main

    print("$ ematch-jax " + " ".join(argv), flush=True)
    rc = main(argv)
    if rc:
        raise SystemExit(f"`ematch-jax {argv[0]}` failed with exit status {rc}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="runs/builtin", help="working folder (data, cache, train, heldout)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the recipe's)")
    p.add_argument("--workers", type=int, default=2, help="processes simulating the training data")
    p.add_argument("--ops", default="cpu", choices=("auto", "cpu", "xla"), help="training ops (default cpu)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="a training override passed to `ematch-jax train --set` (repeatable)")
    p.add_argument("--install", action="store_true", help=f"write the result to ematch_jax/builtin/{NAME}")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    out = Path(args.out)
    quiet = ["--no-progress"] if args.no_progress else []
    data, cache, workdir, heldout = out / "data", out / "cache", out / "train", out / "heldout"
    seconds: dict[str, float] = {}

    t0 = time.perf_counter()
    synth = ["synth", str(data), "--sequences", str(DATA["sequences"]), "--val-sequences", str(DATA["val_sequences"]),
             "--test-sequences", "0", "--height", str(DATA["height"]), "--width", str(DATA["width"]),
             "--duration-s", str(DATA["duration_s"]), "--seed", str(DATA["seed"]), "--ranges", DATA["ranges"],
             "--workers", str(args.workers)]
    if _synth_matches(data):
        print(f"{data}: already there, kept")
    else:
        _cli(synth + ["--force", *quiet])
    seconds["synth"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    cache_cmd = ["cache-voxels", "--data", str(data), "--task", "both", "--split", "all", "--out", str(cache)]
    _cli(cache_cmd + quiet)
    seconds["cache"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    train = ["train", "--data", str(data), "--task", "unified", "--recipe", "synthetic-cpu", "--workdir", str(workdir),
             "--cache-dir", str(cache), "--seed", "0", "--ops", args.ops]
    if args.steps:
        train += ["--steps", str(args.steps)]
    for item in args.overrides:
        train += ["--set", item]
    _cli(train + quiet)
    seconds["train"] = time.perf_counter() - t0
    model_dir = workdir / "export" / "last"

    from ematch_jax.eval.heldout import HELDOUT_SETTINGS, build_heldout, evaluate_heldout, pooled

    t0 = time.perf_counter()
    build_heldout(heldout, workers=args.workers, progress=not args.no_progress)
    doc = evaluate_heldout(heldout, {"model": str(model_dir)}, opencv=True, progress=not args.no_progress)
    seconds["heldout"] = time.perf_counter() - t0
    metrics = {
        "flow_epe": pooled(doc, "flow", "model"), "flow_epe_zero_flow": pooled(doc, "flow", "zero flow"),
        "disparity_mae": pooled(doc, "disparity", "model"),
        "disparity_mae_best_constant": pooled(doc, "disparity", "best constant"),
    }
    summary = {
        "name": NAME, "data": DATA, "heldout_settings": HELDOUT_SETTINGS, "heldout": metrics,
        "heldout_per_sample": {t: next(r["result"]["per_sample"] for r in doc["rows"][t] if r["name"] == "model")
                               for t in doc["rows"]},
        "heldout_buckets": {t: {r["name"]: {k: b["pooled"] for k, b in r["result"]["buckets"].items()}
                                for r in doc["rows"][t]} for t in doc["rows"]},
        "commands": ["ematch-jax " + " ".join(c) for c in (synth, cache_cmd, train)],
        "seconds": {k: round(v, 1) for k, v in seconds.items()},
        "machine": {"cpu": platform.processor() or platform.machine(), "python": platform.python_version()},
    }
    (out / "summary.json").write_text(json.dumps({**summary, "rows": doc["rows"]}, indent=2) + "\n")
    print(json.dumps(summary | {"heldout_per_sample": "(in summary.json)"}, indent=2))
    if args.install:
        install(model_dir, summary)
    return 0


def _synth_matches(data: Path) -> bool:
    try:
        doc = json.loads((data / "synth_info.json").read_text())
    except (OSError, ValueError):
        return False
    from ematch_jax.synth.dataset import SYNTH_VERSION

    return (doc.get("version") == SYNTH_VERSION and doc.get("scenes") == "train" and doc.get("ranges") == DATA["ranges"]
            and all(doc.get(k) == DATA[k] for k in ("seed", "height", "width", "duration_s"))
            and len(doc["splits"]["train"]) == DATA["sequences"] and len(doc["splits"]["val"]) == DATA["val_sequences"])


def install(model_dir: Path, summary: dict) -> Path:
    """Copy ``model_dir`` into the package as ``builtin/NAME`` with ``summary`` in its metadata."""
    from ematch_jax.io.model_dir import BUILTIN_ROOT, load_params, read_config, save_model

    cfg, meta = read_config(model_dir)
    params = load_params(model_dir)
    meta = {k: v for k, v in meta.items() if k not in ("workdir", "data")}  # no paths of this machine
    target = save_model(BUILTIN_ROOT / NAME, cfg, params, {**meta, "builtin": summary})
    size = sum(f.stat().st_size for f in target.rglob("*") if f.is_file())
    print(f"installed {target} ({size / 1e6:.2f} MB)")
    return target


if __name__ == "__main__":
    sys.exit(main())
