"""Evidence that training works: single-task, unified and cross-task tiny models on synthetic data.

    python experiments/train_study.py --out runs/train_study                # ~5-10 min on 2 CPU cores
    python experiments/train_study.py --out /tmp/ts --steps 20 --val-every 10   # smoke run

Runs (equal budgets: every run makes ``--steps`` updates per trained task):

- ``flow``: flow only; ``disparity``: disparity only;
- ``unified``: each step one flow and one disparity update (the release's alternation);
- ``cross-flow``: flow, initialised from the ``disparity`` run's final model (shared encoder,
  attention and upsampler restored; fresh flow head); ``cross-disparity``: the converse.

Each run validates every ``--val-every`` steps on the held-out synthetic sequences (pooled EPE / MAE,
``ematch_jax.metrics``). Writes ``results.json``, ``results.md`` (final and first-validation numbers,
and whether unified >= single and cross-task init converges faster) and ``curves.png`` (training loss
and validation curves). Zero-flow / zero-disparity errors of the same validation set are given as
a reference floor.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

RUNS = ("flow", "disparity", "unified", "cross-flow", "cross-disparity")


def _val_curve(workdir: Path, task: str) -> list[tuple[int, float]]:
    from ematch_jax.train.logging import read_metrics

    key = f"{task}/{'EPE' if task == 'flow' else 'MAE'}"
    return [(r["step"], r[key]) for r in read_metrics(workdir) if r["kind"] == "val" and isinstance(r.get(key), float)]


def _train_curve(workdir: Path, task: str) -> list[tuple[int, float]]:
    from ematch_jax.train.logging import read_metrics

    key = f"{task}/loss"
    return [(r["step"], r[key]) for r in read_metrics(workdir) if r["kind"] == "train" and isinstance(r.get(key), float)]


def zero_baselines(data: Path, max_samples: int | None) -> dict:
    import numpy as np

    from ematch_jax.data.dsec import DSECDisparity, DSECFlow
    from ematch_jax.evaluation import evaluate

    out = {}
    for task, cls, key in (("flow", DSECFlow, "EPE"), ("disparity", DSECDisparity, "MAE")):
        ds = cls(data, "val")
        zero = (lambda v0, v1: np.zeros(v0.shape[:3] + (2,), np.float32)) if task == "flow" else (
            lambda v0, v1: np.zeros(v0.shape[:3], np.float32))
        out[task] = evaluate(zero, ds, task, max_samples=max_samples, progress=False)["overall"]["pooled"][key]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder (runs, table, plot)")
    ap.add_argument("--data", default=None, help="DSEC-format data (default: synthesise into OUT/data)")
    ap.add_argument("--sequences", type=int, default=5, help="synthetic sequences when synthesising")
    ap.add_argument("--height", type=int, default=96)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--steps", type=int, default=150, help="updates per task and run")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--crop", default="64x96")
    ap.add_argument("--val-every", type=int, default=25)
    ap.add_argument("--val-max-samples", type=int, default=16)
    ap.add_argument("--lr", type=float, default=4e-4)
    ap.add_argument("--runs", default=",".join(RUNS), help=f"subset of {','.join(RUNS)}")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="extra training overrides")
    args = ap.parse_args(argv)

    from ematch_jax.train.recipes import apply_overrides, get_recipe
    from ematch_jax.train.trainer import train

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    data = Path(args.data) if args.data else out / "data"
    if not args.data and not (data / "ematch_splits.json").exists():
        from ematch_jax.data.synth import write_dataset

        write_dataset(data, sequences=args.sequences, seed=0, height=args.height, width=args.width,
                      duration_s=2.0, test_sequences=0)
    runs = [r for r in args.runs.split(",") if r]
    base = dict(data=str(data), steps=args.steps, batch_size=args.batch_size, lr=args.lr, val_every=args.val_every,
                val_max_samples=args.val_max_samples, ckpt_every=max(args.steps, 1), log_every=max(1, args.steps // 30),
                progress=False)
    common = ["crop=" + args.crop, *args.overrides]
    results: dict = {}
    t_all = time.perf_counter()
    for name in runs:
        mode = {"cross-flow": "flow", "cross-disparity": "disparity"}.get(name, name)
        kw = dict(base, mode=mode, workdir=str(out / name))
        if name.startswith("cross-"):
            src = out / ("disparity" if mode == "flow" else "flow") / "export" / "last"
            if not src.exists():
                print(f"skip {name}: {src} missing (run the single-task runs first)", file=sys.stderr)
                continue
            kw["init_from"] = str(src)
        cfg = apply_overrides(get_recipe("tiny", **kw), common)
        t = time.perf_counter()
        summary = train(cfg)
        wd = Path(cfg.workdir)
        results[name] = {
            "mode": mode,
            "seconds": time.perf_counter() - t,
            "val": {task: _val_curve(wd, task) for task in cfg.tasks},
            "train_loss": {task: _train_curve(wd, task) for task in cfg.tasks},
            "final": {task: (_val_curve(wd, task)[-1][1] if _val_curve(wd, task) else None) for task in cfg.tasks},
            "init_from": summary.get("init_from"),
        }
        print(f"{name}: {results[name]['final']} in {results[name]['seconds']:.0f} s", file=sys.stderr)
    zero = zero_baselines(data, args.val_max_samples)

    # ---- verdicts
    def final(run, task):
        return results.get(run, {}).get("final", {}).get(task)

    def first(run, task):
        v = results.get(run, {}).get("val", {}).get(task) or []
        return v[0][1] if v else None

    def auc(run, task):
        v = results.get(run, {}).get("val", {}).get(task) or []
        return sum(x for _, x in v) / len(v) if v else None

    verdict = {}
    for task in ("flow", "disparity"):
        s, u, c = final(task, task), final("unified", task), final(f"cross-{task}", task)
        verdict[task] = {
            "single": s, "unified": u, "cross": c, "zero": zero[task],
            "unified_at_least_as_good": (u <= s) if None not in (u, s) else None,
            "cross_first_val": first(f"cross-{task}", task), "single_first_val": first(task, task),
            "cross_mean_val": auc(f"cross-{task}", task), "single_mean_val": auc(task, task),
        }
        cf, sf = verdict[task]["cross_mean_val"], verdict[task]["single_mean_val"]
        verdict[task]["cross_converges_faster"] = (cf < sf) if None not in (cf, sf) else None
    doc = {"settings": vars(args), "data": str(data), "results": results, "verdict": verdict,
           "seconds": time.perf_counter() - t_all}
    (out / "results.json").write_text(json.dumps(doc, indent=2))

    lines = [f"# Training study (tiny model, synthetic data, {args.steps} updates per task, crop {args.crop}, "
             f"batch {args.batch_size})", "",
             "Validation on the held-out synthetic sequences, pooled (flow EPE / disparity MAE, px; lower is better).", "",
             "| task | zero | single | unified | cross-task init | single, first val | cross, first val | single, mean of val | cross, mean of val |",
             "|---|---|---|---|---|---|---|---|---|"]

    def f(x):
        return "-" if x is None else f"{x:.3f}"

    for task, v in verdict.items():
        lines.append(f"| {task} | {f(v['zero'])} | {f(v['single'])} | {f(v['unified'])} | {f(v['cross'])} | "
                     f"{f(v['single_first_val'])} | {f(v['cross_first_val'])} | {f(v['single_mean_val'])} | {f(v['cross_mean_val'])} |")
    lines += ["", *[f"- {task}: unified >= single: {v['unified_at_least_as_good']}; cross-task init converges faster "
                    f"(lower mean validation error over the run): {v['cross_converges_faster']}" for task, v in verdict.items()],
              "", f"Total {doc['seconds']:.0f} s."]
    (out / "results.md").write_text("\n".join(lines) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 7))
    for col, task in enumerate(("flow", "disparity")):
        for name, r in results.items():
            if task in r["train_loss"] and r["train_loss"][task]:
                xs, ys = zip(*r["train_loss"][task])
                axes[0, col].plot(xs, ys, label=name)
            if task in r["val"] and r["val"][task]:
                xs, ys = zip(*r["val"][task])
                axes[1, col].plot(xs, ys, marker="o", label=name)
        axes[1, col].axhline(zero[task], color="grey", ls="--", label="zero prediction")
        axes[0, col].set_title(f"{task}: training loss")
        axes[1, col].set_title(f"{task}: validation {'EPE' if task == 'flow' else 'MAE'} (px)")
        for ax in axes[:, col]:
            ax.set_xlabel("step")
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
