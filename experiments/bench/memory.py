"""Peak memory of the train step and of inference, each variant in a fresh process; prints JSON.

    python experiments/benchmarks.py memory                          # the performance page's rows (slow)
    python experiments/benchmarks.py memory --train 288x384 --infer none --ops cpu --remat false,auto
    python experiments/benchmarks.py memory --quick                  # smoke test: tiny model at 64x64
    python experiments/benchmarks.py memory --release-src /tmp/EMatch --release-python /tmp/rel/bin/python \
        --isa avx2                          # the release's peak beside ours; the AVX2 kernels on any x86 host

Per variant (mode, crop, ops, ``model.remat``, malloc) a child process reports its resident set at each
stage: after the imports, after building the state (inference), after compiling (the train step: state and
compilation together; ``state_gb`` is the state's own bytes), after each of ``--calls`` calls (8), as the peak
so far (``VmHWM``) and the current set (``VmRSS``), with XLA's own accounting of the compiled program (``memory_analysis``: argument, output,
temporary and generated-code bytes). So the peak splits into compilation (the high-water mark reached
before the first call), parameters + optimiser state (arguments), saved activations and temporaries
(``temp``). No timing: the numbers are not disturbed by other processes on the machine.

``--release-src`` adds the authors' release (``bench/release.py``: its train step or inference, one mode and crop
per fresh process) as the last column, and each of our cells gains its ratio to it. ``--malloc system`` runs
the child with glibc's own malloc settings (``EMATCH_JAX_HOST_MALLOC=system``)
instead of :func:`ematch_jax.kernels.host_memory.keep_freed_memory`, which keeps the heap's peak.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

_GB = 1e9


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    return 0


def _stage(stages: dict, name: str) -> None:
    stages[name] = {"hwm_gb": round(_status_kib("VmHWM") * 1024 / _GB, 3),
                    "rss_gb": round(_status_kib("VmRSS") * 1024 / _GB, 3)}


def _memory(compiled) -> dict | None:
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "temp_size_in_bytes", "alias_size_in_bytes",
            "generated_code_size_in_bytes")
    return {k.removesuffix("_size_in_bytes") + "_gb": round(int(getattr(m, k)) / _GB, 3) for k in keys if hasattr(m, k)}


def child(args) -> dict:
    """One variant in this process (see the module docstring)."""
    stages: dict = {}
    from bench import common  # noqa: F401 - applies keep_freed_memory unless EMATCH_JAX_HOST_MALLOC=system
    import jax
    import numpy as np

    from ematch_jax.kernels import resolve_ops
    from ematch_jax.kernels.host_memory import keep_freed_memory

    from ematch_jax.kernels.options import CpuOptions

    ops = resolve_ops(args.ops, CpuOptions(isa=args.isa))
    h, w = (int(x) for x in args.crop.split("x"))
    overrides = {"remat": _remat_value(args.remat)}
    _stage(stages, "imports")
    out = {"mode": args.mode, "crop": args.crop, "batch": args.batch, "ops": args.ops, "remat": args.remat,
           "task": args.task, "preset": args.preset, "malloc_kept": keep_freed_memory(),
           "isa": common.native_isa(ops)}
    if args.mode == "train":
        from bench.train import prepare_step

        # prepare_step builds the state, lowers and compiles: the state's own bytes are state_gb (and the
        # compiled program's argument bytes), the rest of the "compiled" stage is compilation
        prep = prepare_step(args.task, args.preset, h, w, args.batch, overrides, ops=ops)
        _stage(stages, "compiled")
        compiled, state, b = prep["compiled"], prep["state"], prep["batch"]
        out["parameters"] = int(sum(x.size for x in jax.tree.leaves(prep["params"])))
        out["state_gb"] = round(sum(x.nbytes for x in jax.tree.leaves(state)) / _GB, 3)
        out["memory_analysis"] = _memory(compiled)
        for i in range(args.calls):
            state, m = compiled(state, b, None)
            jax.block_until_ready(m)
            _stage(stages, f"call_{i + 1}")
        out["loss"] = float(m[f"{args.task}/loss"])
    else:
        from flax import nnx

        from ematch_jax.model import EMatch, get_config

        cfg = get_config(args.preset, tasks=(args.task,), **overrides)
        model = EMatch(cfg, ops=ops, rngs=nnx.Rngs(0))
        graphdef, params = nnx.split(model)
        _stage(stages, "state")
        rng = np.random.default_rng(0)
        v = [jax.numpy.asarray(rng.normal(size=(args.batch, h, w, cfg.bins)).astype(np.float32)) for _ in range(2)]
        from ematch_jax.model import forward

        fn = jax.jit(lambda p, a, c: forward(graphdef, p, a, c, task=args.task, train=False))
        compiled = fn.lower(params, *v).compile()
        _stage(stages, "compiled")
        out["memory_analysis"] = _memory(compiled)
        for i in range(args.calls):
            jax.block_until_ready(compiled(params, *v))
            _stage(stages, f"call_{i + 1}")
    out["device_peak_gb"] = (lambda b: None if b is None else round(b / _GB, 3))(common.device_peak_bytes())
    out["stages"] = stages
    out["peak_rss_gb"] = max(s["hwm_gb"] for s in stages.values())
    out["calls"] = args.calls
    # what the heap gained after the first call: fragmentation of a kept heap shows here, not in one or two calls
    out["growth_after_first_call_gb"] = round(stages[f"call_{args.calls}"]["hwm_gb"] - stages["call_1"]["hwm_gb"], 3)
    return out


def release_row(python: str, src: str, mode: str, crop: str, task: str, batch: int) -> dict:
    """The authors' release (``bench/release.py`` in its own python) for one mode, crop and task, in a fresh
    process: a row of the table with its peak resident set (``ops="release"``)."""
    from bench.release import environment

    h, w = crop.split("x")
    cmd = [python, str(Path(__file__).resolve().parent / "release.py"), "--release-src", src, "--mode", mode,
           "--tasks", task, "--height", h, "--width", w, "--batch", str(batch), "--repeats", "1", "--warmup", "1"]
    p = subprocess.run(cmd, capture_output=True, text=True, env=environment(src))
    row = {"mode": mode, "crop": crop, "batch": batch, "ops": "release", "remat": "-", "task": task,
           "malloc_kept": True}
    if p.returncode != 0:
        return {**row, "error": (p.stderr.strip().splitlines() or ["exit %d" % p.returncode])[-1]}
    doc = json.loads(p.stdout)
    return {**row, "peak_rss_gb": doc["peak_rss_gb"], "torch_version": doc.get("torch_version"),
            "seconds": doc[mode][task]["median_s"]}


def _remat_value(text: str):
    low = text.strip().lower()
    return {"true": True, "false": False}.get(low, low)


def _run_child(argv: list[str], malloc: str) -> dict:
    env = dict(os.environ)
    if malloc == "system":
        env["EMATCH_JAX_HOST_MALLOC"] = "system"
    here = Path(__file__).resolve().parent
    env["PYTHONPATH"] = os.pathsep.join([str(here.parent), *filter(None, [env.get("PYTHONPATH")])])
    p = subprocess.run([sys.executable, "-m", "bench.memory", "--child", *argv], env=env, capture_output=True,
                       text=True)
    if p.returncode != 0:
        return {"error": (p.stderr.strip().splitlines() or ["exit %d" % p.returncode])[-1], "argv": argv}
    return json.loads(p.stdout)


def variants(args) -> list[list[str]]:
    """The child argument lists of every (mode, crop, ops, remat, malloc) asked for."""
    out = []
    for mode, crops in (("train", args.train), ("infer", args.infer)):
        for crop in filter(None, crops.split(",")):
            if crop == "none":
                continue
            for ops in args.ops.split(","):
                for remat in (args.remat.split(",") if mode == "train" else ["false"]):
                    for malloc in args.malloc.split(","):
                        out.append(["--mode", mode, "--crop", crop, "--ops", ops, "--remat", remat,
                                    "--task", args.task, "--preset", args.preset, "--batch", str(args.batch),
                                    "--isa", args.isa, "--calls", str(args.calls), "--malloc", malloc])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train", default="288x384,480x640", help="train-step crops HxW, comma-separated ('none')")
    ap.add_argument("--infer", default="480x640", help="inference crops HxW, comma-separated ('none')")
    ap.add_argument("--ops", default="xla,cpu", help="the model's operations: xla, cpu, auto (comma-separated)")
    ap.add_argument("--remat", default="false,auto", help="model.remat values of the train step (comma-separated)")
    ap.add_argument("--malloc", default="kept", help="kept (keep_freed_memory, the commands' default), system")
    ap.add_argument("--task", default="flow", choices=("flow", "disparity"))
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--isa", default="auto", choices=("auto", "avx2", "avx512f"),
                    help="instruction set of the native kernels (CpuOptions.isa; avx2 runs anywhere they run)")
    ap.add_argument("--release-src", metavar="DIR", help="checkout of BIT-Vision/EMatch: also the release's peak, "
                    "one fresh process per (mode, crop), the paper model's crops only")
    ap.add_argument("--release-python", metavar="PY", default=sys.executable,
                    help="python with torch for bench/release.py (default: this one)")
    ap.add_argument("--calls", type=int, default=8, help="calls of the compiled step per variant (the peak is the "
                    "highest of all: a kept heap can grow by fragmentation over several calls)")
    ap.add_argument("--quick", action="store_true", help="smoke test: tiny model, 64x64, XLA's ops")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--mode", default="train", help=argparse.SUPPRESS)
    ap.add_argument("--crop", default="288x384", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return 0
    if args.quick:
        args.preset, args.train, args.infer, args.ops = "tiny", "64x64", "64x64", "xla"
    rows = []
    for v in variants(args):
        row = _run_child(v, v[-1])
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)  # progress: each row as it comes
    if args.release_src and args.preset != "paper":
        print(f"--release-src: the release is the paper model; not measured beside --preset {args.preset}",
              file=sys.stderr)
    elif args.release_src:
        for mode, crops in (("train", args.train), ("infer", args.infer)):
            for crop in (c for c in crops.split(",") if c and c != "none"):
                row = release_row(args.release_python, args.release_src, mode, crop, args.task, args.batch)
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
    import shlex

    command = "python experiments/benchmarks.py memory " + shlex.join(sys.argv[1:] if argv is None else argv)
    print(json.dumps({"benchmark": "memory", "command": command.strip(), "rows": rows}, indent=2))
    return 0



def _row_key(r: dict) -> tuple:
    return (r.get("mode"), r.get("crop"))


def table(rows: list[dict]) -> list[str]:
    """Markdown lines of the performance page's memory table: one line per (mode, crop), one column per
    (ops, remat) measured: peak resident set, XLA's temporary bytes in brackets and, where the release was
    measured (``ops="release"``, the last column), the ratio to its peak."""
    ok = [r for r in rows if "error" not in r]
    if not ok:
        return []
    cols = sorted({(r["ops"], r["remat"], r.get("malloc_kept", True)) for r in ok},
                  key=lambda c: (c[0] == "release", c[0] != "cpu", c[1] != "false", c[1], not c[2]))
    names = {"cpu": "`cpu_ops()`", "xla": "XLA `Ops()`", "auto": "`resolve_ops('auto')`"}
    head = [("release (PyTorch)" if o == "release" else f"{names.get(o, o)}, remat={m}")
            + ("" if kept else ", system malloc") for o, m, kept in cols]
    has_release = any(o == "release" for o, _, _ in cols)
    lines = [f"| peak resident memory (XLA temp{'; / release' if has_release else ''}) | " + " | ".join(head) + " |",
             "|---" * (len(cols) + 1) + "|"]
    for key in dict.fromkeys(_row_key(r) for r in ok):
        mode, crop = key
        release = next((r["peak_rss_gb"] for r in ok if _row_key(r) == key and r["ops"] == "release"), None)
        cells = []
        for o, m, kept in cols:
            hit = [r for r in ok if _row_key(r) == key and (r["ops"], r["remat"], r.get("malloc_kept", True)) == (o, m, kept)]
            if mode == "infer" and m not in ("false", "-") and not hit:
                cells.append("-")  # remat acts on gradients only
            elif not hit:
                cells.append("not measured")
            else:
                temp = (hit[0].get("memory_analysis") or {}).get("temp_gb")
                cell = f"{hit[0]['peak_rss_gb']:.2f} GB" + (f" ({temp:.2f})" if temp is not None else "")
                if release and o != "release":
                    cell += f"; {hit[0]['peak_rss_gb'] / release:.2f}x"
                cells.append(cell)
        ours = next((r for r in ok if _row_key(r) == key and r["ops"] != "release"), ok[0])
        what = "train step" if mode == "train" else "inference"
        lines.append(f"| {what} {crop}, {ours.get('task', 'flow')}, batch {ours.get('batch', 1)} | "
                     + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    raise SystemExit(main())
