#!/usr/bin/env python
"""Time the authors' released PyTorch EMatch on this machine, to compare with ematch-jax's benchmarks.

Needs PyTorch and a checkout of the release (github.com/BIT-Vision/EMatch), neither of which
ematch-jax installs or imports: it runs in its own environment, with the checkout on ``PYTHONPATH``
(:func:`environment`), which ``benchmarks.py release`` sets up, e.g.

    python -m venv /tmp/rel && /tmp/rel/bin/pip install torch numpy einops pyyaml
    git clone https://github.com/BIT-Vision/EMatch /tmp/EMatch
    python experiments/benchmarks.py release --release-python /tmp/rel/bin/python --release-src /tmp/EMatch --mode train --repeats 3
    python experiments/benchmarks.py release --release-python /tmp/rel/bin/python --release-src /tmp/EMatch --mode infer --repeats 3

and compare with ``benchmarks.py train`` (train, 288x384) and ``benchmarks.py model`` (inference, 480x640) run on
the same, otherwise idle machine.

Measures, for the released *unified* model (models/configs_model/ematch/unified.yaml, both heads):
  train: one training step exactly as train_dsec_ematch_unified.py does it --
         model(v0, v1[, task='disparity']) in train mode -> 8 predictions, the release's
         flow_loss_func / disparity_loss_func (gamma 0.8, max 400, incl. their .item() metrics),
         torch.isnan(loss) check, grads set to None, backward, clip_grad_norm_(1.0),
         AdamW(lr 3e-4, torch default weight_decay 0.01) step. One shared optimizer, as released.
         (OneCycleLR is not stepped: negligible cost, and lr does not change the timing.)
  infer: model.eval(), torch.no_grad(), model(v0, v1[, task]) -> 1 prediction.
Median seconds per call over --repeats after --warmup untimed calls, and the process's peak resident set
(``peak_rss_gb``: ``benchmarks.py memory --release-src`` runs one mode and task per process). Prints one JSON object.

Inputs are random: voxels (B,15,H,W) ~ N(0,1) for both views; flow GT (B,2,H,W) ~ N(0,5) with a
float valid mask (B,H,W) (~80% ones); disparity GT (B,H,W) positive in [0.5, 60.5) with mask (B,H,W).
"""
import argparse
import json
import os
import platform
import statistics
import sys
import time

import numpy as np

torch = None  # imported in main(), from the release's environment

GAMMA = 0.8      # train_dsec_ematch_unified.py --gamma default
MAX_FLOW = 400   # --max_flow default (disparity loss keeps its own max_disp=400 default)
LR = 3e-4        # stage-1 peak lr
GRAD_CLIP = 1.0


def environment(src: str, base: dict | None = None) -> dict:
    """The environment this script runs in: ``base`` (default: this process's) with the release's checkout
    ``src`` first on ``PYTHONPATH``, so that its own modules (``models``, ``loss``) import."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join([os.path.abspath(src)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    return env


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--height", type=int, default=None,
                   help="override H for every mode (default: 288 train, 480 infer)")
    p.add_argument("--width", type=int, default=None,
                   help="override W for every mode (default: 384 train, 640 infer)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--tasks", default="flow,disparity", help="comma list of flow,disparity")
    p.add_argument("--mode", choices=["train", "infer", "both"], default="both")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--release-src", default=os.environ.get("EMATCH_RELEASE_SRC"),
                   help="checkout of BIT-Vision/EMatch (default: $EMATCH_RELEASE_SRC)")
    p.add_argument("--config", default=None,
                   help="model YAML (default: <release-src>/models/configs_model/ematch/unified.yaml)")
    return p.parse_args(argv)


def sync(device):
    if device.type == "cuda":
        torch.cuda.synchronize()


def make_batch(task, b, h, w, device, gen):
    v0 = torch.randn(b, 15, h, w, generator=gen).to(device)
    v1 = torch.randn(b, 15, h, w, generator=gen).to(device)
    if task == "flow":
        gt = (torch.randn(b, 2, h, w, generator=gen) * 5.0).to(device)
    else:
        gt = (torch.rand(b, h, w, generator=gen) * 60.0 + 0.5).to(device)
    valid = (torch.rand(b, h, w, generator=gen) < 0.8).float().to(device)
    return v0, v1, gt, valid


def forward(model, task, v0, v1):
    if task == "flow":
        return model(v0, v1)["flow_preds"]           # release default task='flow'
    return model(v0, v1, task="disparity")["disparity_preds"]


def train_step(model, optimizer, task, v0, v1, gt, valid):
    """One step as in train_dsec_ematch_unified.py. Returns (loss float, grad-norm float, preds)."""
    preds = forward(model, task, v0, v1)
    if task == "flow":
        loss, _metrics = flow_loss_func(preds, gt, valid, gamma=GAMMA, max_flow=MAX_FLOW)
    else:
        loss, _metrics = disparity_loss_func(preds, gt, valid, gamma=GAMMA, max_flow=MAX_FLOW)
    if torch.isnan(loss):
        raise RuntimeError("bench/release.py: NaN loss for task %s" % task)
    for p in model.parameters():
        p.grad = None
    loss.backward()
    gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)
    optimizer.step()
    return float(loss.detach()), float(gnorm), preds


def timed(fn, n_warm, n_rep, device):
    for _ in range(n_warm):
        out = fn()
    sync(device)
    times = []
    for _ in range(n_rep):
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        times.append(time.perf_counter() - t0)
    return times, out


def summary(times):
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "times_s": [round(t, 4) for t in times]}


def main(argv=None):
    global torch, EventMatch, flow_loss_func, disparity_loss_func
    args = parse_args(argv)
    src = args.release_src
    if not src or not os.path.isfile(os.path.join(src, "models", "ematch", "ematch.py")):
        sys.exit(f"bench/release.py: --release-src must be a checkout of BIT-Vision/EMatch "
                 f"(no models/ematch/ematch.py under {src!r})")
    import torch as _torch
    import yaml
    try:
        from loss.loss_disparity import disparity_loss_func
        from loss.loss_flow import flow_loss_func
        from models.ematch.ematch import EventMatch  # the release's own code
    except ImportError as e:
        sys.exit(f"bench/release.py: the release's modules do not import ({e}): its checkout {src!r} must be on "
                 f"PYTHONPATH (`python experiments/benchmarks.py release --release-src DIR` puts it there)")

    torch = _torch
    config = args.config or os.path.join(src, "models/configs_model/ematch/unified.yaml")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True   # as the release's train script
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    for t in tasks:
        if t not in ("flow", "disparity"):
            sys.exit("bench/release.py: unknown task %r (use flow,disparity)" % t)
    sizes = {"train": (args.height or 288, args.width or 384),
             "infer": (args.height or 480, args.width or 640)}
    for m, (h, w) in sizes.items():
        if h % 32 or w % 32:
            sys.exit("bench/release.py: %s size %dx%d must be divisible by 32" % (m, h, w))

    with open(config) as f:
        cfg = yaml.safe_load(f)
    model = EventMatch(cfg).to(device)
    # torch.optim.AdamW default weight_decay is 0.01; the release passes only lr.
    optimizer = torch.optim.AdamW(model.parameters(), lr=LR)
    gen = torch.Generator().manual_seed(args.seed)

    result = {
        "what": "released PyTorch EMatch (BIT-Vision/EMatch), unified model",
        "torch_version": torch.__version__,
        "torch_num_threads": torch.get_num_threads(),
        "torch_num_interop_threads": torch.get_num_interop_threads(),
        "os_cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
        "device": str(device),
        "batch": args.batch, "repeats": args.repeats, "warmup": args.warmup,
        "num_params": sum(p.numel() for p in model.parameters()),
        "train": {}, "infer": {},
    }

    modes = ["train", "infer"] if args.mode == "both" else [args.mode]
    for mode in modes:
        h, w = sizes[mode]
        for task in tasks:
            v0, v1, gt, valid = make_batch(task, args.batch, h, w, device, gen)
            if mode == "train":
                model.train()
                times, (loss, gnorm, preds) = timed(
                    lambda: train_step(model, optimizer, task, v0, v1, gt, valid),
                    args.warmup, args.repeats, device)
                head = "refine_flow." if task == "flow" else "refine_disparity."
                other = "refine_disparity." if task == "flow" else "refine_flow."
                named = dict(model.named_parameters())
                entry = summary(times)
                entry.update({
                    "height": h, "width": w,
                    "num_preds": len(preds),
                    "pred_shapes": sorted({tuple(p.shape) for p in preds}),
                    "last_loss": loss, "last_loss_finite": bool(np.isfinite(loss)),
                    "last_grad_norm_preclip": gnorm,
                    "params_with_grad": sum(p.grad is not None for p in named.values()),
                    "own_head_has_grad": any(named[k].grad is not None and float(named[k].grad.abs().sum()) > 0
                                             for k in named if k.startswith(head)),
                    "other_head_has_grad": any(named[k].grad is not None for k in named if k.startswith(other)),
                    "backbone_has_grad": any(named[k].grad is not None and float(named[k].grad.abs().sum()) > 0
                                             for k in named if k.startswith("backbone.")),
                })
            else:
                model.eval()

                def infer():
                    with torch.no_grad():
                        return forward(model, task, v0, v1)
                times, preds = timed(infer, args.warmup, args.repeats, device)
                entry = summary(times)
                entry.update({"height": h, "width": w, "num_preds": len(preds),
                              "pred_shapes": sorted({tuple(p.shape) for p in preds}),
                              "pred_finite": bool(torch.isfinite(preds[-1]).all())})
            result[mode][task] = entry
            print("bench/release.py: %s %s %dx%d median %.3f s" % (mode, task, h, w, entry["median_s"]),
                  file=sys.stderr, flush=True)
    result["peak_rss_gb"] = peak_rss_gb()
    print(json.dumps(result, indent=1))


def peak_rss_gb() -> float | None:
    """This process's peak resident set so far (``VmHWM``, GB); None where /proc is not there."""
    try:
        with open("/proc/self/status") as f:
            kib = next(int(line.split()[1]) for line in f if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return None
    return round(kib * 1024 / 1e9, 3)


if __name__ == "__main__":
    main()
