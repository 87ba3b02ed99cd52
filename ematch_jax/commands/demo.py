"""``ematch-jax demo``: the whole pipeline on embedded synthetic data, in a few minutes on a CPU.

1. ``synth``: a small synthetic DSEC-format stereo event dataset (training, held-out and test sequences);
2. ``cache-voxels``: its voxel grids, so training does not re-slice h5 files;
3. ``train``: the tiny unified model (one flow and one disparity update per step);
4. ``eval``: the model and the trivial baselines (zero flow, best constant disparity) on the held-out
   sequences, with pictures of predictions beside the input voxels and the ground truth;
5. a summary (``summary.json`` and ``summary.md``) of how far the model beats the baselines.

Every step is one of the CLI's own commands, run in-process; rerunning the demo with the same
folder resumes: existing data and cache are kept and a finished training run is not repeated.
"""
from __future__ import annotations

import argparse

HELP = "synthesise data, train the tiny unified model, evaluate, draw pictures"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="runs/demo", metavar="DIR", help="demo folder (default runs/demo)")
    p.add_argument("--steps", type=int, default=300, help="training steps of the tiny unified model (default 300)")
    p.add_argument("--sequences", type=int, default=5, help="synthetic training sequences, one fifth held out (default 5)")
    p.add_argument("--height", type=int, default=192, help="synthetic sensor height (default 192)")
    p.add_argument("--width", type=int, default=256, help="synthetic sensor width (default 256)")
    p.add_argument("--duration-s", type=float, default=2.0, help="seconds per synthetic sequence (default 2)")
    p.add_argument("--seed", type=int, default=0, help="seed of data, initialisation and training (default 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="training overrides passed on to `ematch-jax train` (repeatable)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def _step(title: str) -> None:
    print(f"\n=== {title}", flush=True)


def _cli(argv: list[str]) -> None:
    from ematch_jax.cli import main
    from ematch_jax.errors import UserFacingError

    print("$ ematch-jax " + " ".join(argv), flush=True)
    rc = main(argv)
    if rc:
        raise UserFacingError(f"step `ematch-jax {argv[0]}` failed with exit status {rc}")


def _synth_matches(data, args) -> bool:
    import json

    info = data / "synth_info.json"
    if not info.is_file():
        return False
    try:
        doc = json.loads(info.read_text())
    except (OSError, ValueError):
        return False
    want = {"seed": args.seed, "height": args.height, "width": args.width, "duration_s": args.duration_s}
    return ({k: doc.get(k) for k in want} == want
            and len(doc.get("splits", {}).get("train", [])) == args.sequences)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    out = Path(args.out)
    data, cache, workdir, reports = out / "data", out / "cache", out / "train", out / "eval"
    quiet = ["--no-progress"] if args.no_progress else []

    _step("1/5 synthetic DSEC-format data")
    if _synth_matches(data, args):
        print(f"{data}: already there, kept")
    else:
        _cli(["synth", str(data), "--sequences", str(args.sequences), "--test-sequences", "1", "--seed", str(args.seed),
              "--height", str(args.height), "--width", str(args.width), "--duration-s", str(args.duration_s), "--force"])

    _step("2/5 voxel cache")
    _cli(["cache-voxels", "--data", str(data), "--task", "both", "--split", "all", "--out", str(cache), *quiet])

    _step("3/5 train the tiny unified model")
    train_argv = ["train", "--data", str(data), "--task", "unified", "--recipe", "tiny", "--workdir", str(workdir),
                  "--steps", str(args.steps), "--cache-dir", str(cache), "--seed", str(args.seed), *quiet]
    for item in args.overrides:
        train_argv += ["--set", item]
    _cli(train_argv)
    model_dir = workdir / "export" / "last"

    _step("4/5 evaluate on the held-out sequences")
    runs = {
        ("flow", "model"): ["--checkpoint", str(model_dir)],
        ("flow", "zero flow"): ["--baseline", "zero-flow"],
        ("disparity", "model"): ["--checkpoint", str(model_dir)],
        ("disparity", "best constant"): ["--baseline", "constant-disparity"],
    }
    results = {}
    for (task, name), extra in runs.items():
        path = reports / f"{task}_{name.replace(' ', '_')}.json"
        pictures = ["--pictures", str(out / "pictures" / task), "--pictures-per-sequence", "3"] if name == "model" else []
        _cli(["eval", "--data", str(data), "--split", "val", "--task", task, "--out", str(path),
              "--cache-dir", str(cache), *extra, *pictures, *quiet])
        results[(task, name)] = json.loads(path.read_text())["overall"]

    _step("5/5 summary")
    summary = _summarise(results)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    md = _markdown(summary)
    (out / "summary.md").write_text(md)
    print(md)
    print(f"pictures: {out / 'pictures'}   metrics: {reports}   training logs: {workdir}")
    return 0


def _overall(result: dict, key: str) -> float:
    return float(result["pooled"][key])


def _summarise(results: dict) -> dict:
    rows = {}
    for (task, name), res in results.items():
        rows.setdefault(task, {})[name] = dict(res["pooled"])
    flow_model, flow_zero = _overall(results[("flow", "model")], "EPE"), _overall(results[("flow", "zero flow")], "EPE")
    disp_model = _overall(results[("disparity", "model")], "MAE")
    disp_const = _overall(results[("disparity", "best constant")], "MAE")
    return {
        "split": "val (held-out synthetic sequences), pooled over valid pixels",
        "metrics": rows,
        "flow_epe_vs_zero_flow": flow_model / max(flow_zero, 1e-12),
        "disparity_mae_vs_best_constant": disp_model / max(disp_const, 1e-12),
    }


def _markdown(summary: dict) -> str:
    lines = [f"Held-out synthetic sequences ({summary['split']}):", ""]
    for task, cols in (("flow", ("EPE", "1PE", "2PE", "3PE", "AE")), ("disparity", ("MAE", "1PE", "2PE", "RMSE"))):
        lines += [f"| {task} | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
        for name, vals in summary["metrics"][task].items():
            lines.append(f"| {name} | " + " | ".join(f"{vals.get(c, float('nan')):.3f}" for c in cols) + " |")
        lines.append("")
    lines.append(f"flow EPE is {summary['flow_epe_vs_zero_flow']:.1%} of zero flow's; "
                 f"disparity MAE is {summary['disparity_mae_vs_best_constant']:.1%} of the best constant's.")
    return "\n".join(lines) + "\n"
