"""The project's performance page: ematch-jax with its CPU kernels (``cpu_ops()``) against plain XLA
(``Ops()``) and, where given, the authors' PyTorch release, measured in one process in interleaved rounds.

    python experiments/benchmarks.py performance --out experiments/performance.md
    python experiments/benchmarks.py performance --out experiments/performance.md \\
        --release-src /tmp/EMatch --release-python /tmp/rel/bin/python      # with the release's column
    python experiments/benchmarks.py performance --quick --out /tmp/perf.md   # smoke run: tiny model, 64x96

Rows: the voxel grid (1M random events at 480x640x15; ``bench.data.random_events``), paper-model
inference at 480x640 and the paper-model train step at 288x384 (batch 1, flow and disparity; set up by
``bench/model.py`` and ``bench/train.py``). The two ematch-jax variants are two models built side by side,
``EMatch(cfg, ops=cpu_ops())`` and ``EMatch(cfg, ops=Ops())``, compiled and warmed before the first
round; for the voxel grid they are its numba CPU kernel and its XLA formulation. Every round runs each
row once per variant, in alternating order (A B, then B A), and then, with ``--release-src``,
``benchmarks.py release`` once in the release's own python (a subprocess per round: one untimed and one
timed call per mode and task). A shared machine's speed drifts by tens of percent within minutes;
interleaving spreads that drift over the columns alike, and the page gives median and range over rounds.

Prints one JSON object on stdout (progress goes to stderr) and writes the markdown page ``--out``.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

EXP = Path(__file__).resolve().parents[1]  # experiments/

from bench import common  # noqa: F401  (keeps freed host memory before JAX's first computation)

VARIANTS = ("cpu_ops", "xla", "cpu_ops_remat")
COLUMNS = {"cpu_ops": "ematch-jax `cpu_ops()`", "xla": "ematch-jax XLA `Ops()`",
           "cpu_ops_remat": "ematch-jax `cpu_ops()`, `model.remat=auto`", "release": "release (PyTorch)"}
#: the rows each variant measures (``cpu_ops_remat``, with ``--remat auto``: rematerialisation acts on the train step)
VARIANT_ROWS = {"cpu_ops_remat": ("train_flow", "train_disparity")}
ROWS = ("voxels", "infer_flow", "infer_disparity", "train_flow", "train_disparity")


def sizes(quick: bool) -> dict:
    """What each row measures: full size, or the smoke run's tiny model at 64x96."""
    if quick:
        return {"preset": "tiny", "events": 1 << 16, "voxel_grid": (64, 96, 15), "infer": (64, 96),
                "train": (64, 96), "rounds": 2, "voxel_calls": 3}
    return {"preset": "paper", "events": 1 << 20, "voxel_grid": (480, 640, 15), "infer": (480, 640),
            "train": (288, 384), "rounds": 5, "voxel_calls": 5}


def row_labels(sz: dict) -> dict:
    h, w, b = sz["voxel_grid"]
    n = sz["events"]
    events = f"{n / 2 ** 20:g}M" if n >= 2 ** 20 else f"{n / 2 ** 10:g}k"
    ih, iw = sz["infer"]
    th, tw = sz["train"]
    model = "" if sz["preset"] == "paper" else f" ({sz['preset']} model)"
    return {"voxels": f"voxel grid, {events} events at {h}x{w}x{b}",
            "infer_flow": f"inference {ih}x{iw}, flow{model}",
            "infer_disparity": f"inference {ih}x{iw}, disparity{model}",
            "train_flow": f"train step {th}x{tw}, flow{model}",
            "train_disparity": f"train step {th}x{tw}, disparity{model}"}


def _log(msg: str) -> None:
    print(f"benchmarks.py performance: {msg}", file=sys.stderr, flush=True)


# ------------------------------------------------------------------------------------------------------
# what one round calls: zero-argument callables that run once and block
# ------------------------------------------------------------------------------------------------------
def voxel_runner(n: int, height: int, width: int, bins: int, backend: str, calls: int):
    """The voxel grid of ``n`` random padded events, as ``bench/data.py`` times it: ``backend="numba"``, the host
    function on NumPy arrays (``host_voxel_grid``: what the dataset readers run on a CPU); ``"xla"``, ``voxel_grid``
    jitted on device-resident arrays. Each call of the returned function runs it ``calls``
    times and returns the median."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from bench.data import random_events
    from ematch_jax.data.voxel import host_voxel_grid, pad_events, voxel_grid

    pe = pad_events(random_events(n, height, width))
    kw = dict(bins=bins, height=height, width=width, backend=backend)
    if backend == "numba":
        def once():
            return host_voxel_grid(pe["x"], pe["y"], pe["t"], pe["p"], valid=pe["valid"], **kw)
    else:
        args = tuple(jnp.asarray(pe[k]) for k in ("x", "y", "t", "p", "valid"))
        f = jax.jit(lambda x, y, t, p, m: voxel_grid(x, y, t, p, valid=m, **kw))

        def once():
            return jax.block_until_ready(f(*args))
    np.asarray(once())  # compile
    once()

    def run() -> float:
        times = []
        for _ in range(calls):
            t0 = time.perf_counter()
            once()
            times.append(time.perf_counter() - t0)
        return statistics.median(times)

    return run


def inference_runner(cfg, params: dict, ops, task: str, height: int, width: int):
    """The inference forward (last prediction) of ``EMatch(cfg, ops=ops)`` holding ``params``, compiled
    by its :class:`~ematch_jax.eval.predictor.Predictor` for one ``(1, height, width, bins)`` pair."""
    import jax

    from bench.model import random_voxels
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.io.model_dir import build_model

    predictor = Predictor(build_model(cfg, params, ops=ops), cfg)
    v0, v1 = random_voxels(1, height, width, cfg.bins)
    compiled = predictor.compiled(v0.shape, task=task, train=False)
    p, j0, j1 = predictor._params, jax.device_put(v0), jax.device_put(v1)
    jax.block_until_ready(compiled(p, j0, j1))  # the first run (allocations)

    def run() -> float:
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(p, j0, j1))
        return time.perf_counter() - t0

    return run


def train_runner(preset: str, ops, task: str, height: int, width: int, overrides: dict | None = None):
    """One full train step (forward, backward, clipping, AdamW) of ``bench.train.prepare_step``'s model
    built with ``ops`` (and model-config ``overrides``, e.g. ``{"remat": "auto"}``); the step donates its state,
    so each call keeps the new one."""
    import jax

    from bench.train import prepare_step

    prep = prepare_step(task, preset, height, width, 1, dict(overrides or {}), ops=ops)
    compiled, batch = prep["compiled"], prep["batch"]
    holder = {"state": prep["state"]}

    def run() -> float:
        t0 = time.perf_counter()
        holder["state"], metrics = compiled(holder["state"], batch, None)
        jax.block_until_ready(metrics)
        return time.perf_counter() - t0

    run()  # the first step (allocations)
    return run


def release_round(python: str, src: str, sz: dict) -> dict | None:
    """One ``benchmarks.py release`` run in the release's python: ``{row: seconds}``, None where it failed."""
    cmd = [python, str(EXP / "bench" / "release.py"), "--release-src", src, "--mode", "both",
           "--repeats", "1", "--warmup", "1", "--tasks", "flow,disparity"]
    if sz["infer"] != (480, 640) or sz["train"] != (288, 384):
        if sz["infer"] != sz["train"]:
            raise ValueError("bench/release.py takes one --height/--width for both modes")
        cmd += ["--height", str(sz["infer"][0]), "--width", str(sz["infer"][1])]
    from bench.release import environment

    proc = subprocess.run(cmd, capture_output=True, text=True, env=environment(src))
    if proc.returncode != 0:
        _log(f"release run failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
        return None
    doc = json.loads(proc.stdout)
    times = {f"{key}_{task}": doc[mode][task]["median_s"]
             for key, mode in (("infer", "infer"), ("train", "train")) for task in ("flow", "disparity")}
    times["_info"] = {k: doc.get(k) for k in ("what", "torch_version", "torch_num_threads", "num_params")}
    return times


# ------------------------------------------------------------------------------------------------------
# the machine, the page
# ------------------------------------------------------------------------------------------------------
def machine_info(cpu_ops_value, cpu_ops_error: str | None) -> dict:
    """CPU model, cores, the native kernels' instruction set (``cpu_ops_value``'s options; None with
    ``cpu_ops_error``, why ``cpu_ops()`` could not be built), jax / jaxlib, date."""
    import importlib.metadata

    import jax

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"cpu": cpu, "cores": os.cpu_count(),
            "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
            "jax": jax.__version__, "jaxlib": importlib.metadata.version("jaxlib"),
            "backend": jax.default_backend(), "device": str(jax.devices()[0]),
            "python": platform.python_version(), "platform": platform.platform(),
            "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")}
    info["native_kernels"] = cpu_ops_value is not None
    info["instruction_set"] = common.native_isa(cpu_ops_value)
    try:
        from ematch_jax.kernels import native

        info["cpu_best_instruction_set"] = native.instruction_set("auto")
    except Exception:  # noqa: BLE001 - the page is written without it
        info["cpu_best_instruction_set"] = None
    if cpu_ops_error:
        info["native_unavailable_reason"] = cpu_ops_error
    return info


def summarise(times: list) -> dict | None:
    if not times:
        return None
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "times_s": [round(t, 6) for t in times]}


def _fmt(seconds: float, unit: str) -> str:
    return f"{seconds * 1e3:.1f}" if unit == "ms" else f"{seconds:.2f}"


def _cell(stats: dict | None) -> str:
    if not stats:
        return "not measured"
    unit = "ms" if stats["median_s"] < 1.0 else "s"
    return (f"{_fmt(stats['median_s'], unit)} {unit} "
            f"({_fmt(stats['min_s'], unit)}-{_fmt(stats['max_s'], unit)})")


def page(doc: dict) -> str:
    m = doc["machine"]
    cols = [v for v in VARIANTS if v in doc.get("variants", ("cpu_ops", "xla"))] + (["release"] if doc["release"] else [])
    isa = m.get("instruction_set") or f"none: XLA's programs run ({m.get('native_unavailable_reason')})"
    if m.get("instruction_set") and m.get("cpu_best_instruction_set") not in (None, m["instruction_set"]):
        isa += f" (`--isa {m['instruction_set']}`; this CPU also runs {m['cpu_best_instruction_set']})"
    lines = ["# Performance", "",
             "Written by `experiments/benchmarks.py`; do not edit by hand. The command that wrote it:", "",
             "```bash", doc["command"], "```", "",
             "| machine | |", "|---|---|",
             f"| CPU | {m['cpu']} |",
             f"| cores | {m['cores']}" + (f" ({m['affinity']} usable)" if m.get("affinity") not in (None, m["cores"]) else "")
             + " |",
             f"| instruction set of the native kernels | {isa} |",
             f"| jax / jaxlib | {m['jax']} / {m['jaxlib']} ({m['backend']}) |"]
    if doc["release"]:
        r = doc["release"]
        lines.append(f"| release | {r.get('what')}, torch {r.get('torch_version')}, "
                     f"{r.get('torch_num_threads')} threads |")
    lines += [f"| date | {m['date']} |", "",
              f"Median over {doc['rounds']} rounds, range (fastest-slowest round) in brackets; batch 1, float32, "
              f"{doc['sizes']['preset']} model, untrained parameters, random inputs.", "",
              "| | " + " | ".join(COLUMNS[c] for c in cols) + " |",
              "|---" * (len(cols) + 1) + "|"]
    for key in (k for k in ROWS if k in doc["rows"]):
        row = doc["rows"][key]
        cells = [_cell(row.get(c)) if key in VARIANT_ROWS.get(c, (key,)) and not (key == "voxels" and c == "release")
                 else "-" for c in cols]
        lines.append(f"| {row['label']} | " + " | ".join(cells) + " |")
    vox = doc["rows"].get("voxels")
    lines += [""]
    if vox:
        lines += [f"Voxel grid: `host_voxel_grid(backend={vox['backends']['cpu_ops']!r})` on NumPy arrays (what "
              "the dataset readers run on a CPU) in the `cpu_ops()` column, "
              f"`backend={vox['backends']['xla']!r}` jitted on device arrays in the XLA column; uniformly random "
              f"padded events, median of {doc['sizes']['voxel_calls']} calls per round."]
    lines += ["Inference: the last prediction, compiled by `Predictor`. Train step: forward, backward, "
              "gradient clipping and AdamW (`experiments/benchmarks.py train`'s step)."]
    if doc["release"]:
        lines.append("Release: `experiments/benchmarks.py release` (the released unified model, its own training "
                     "step and losses), one timed call per round after one untimed one, in its own python.")
    lines += ["", "The two ematch-jax columns are two models built side by side in one process, "
              "`EMatch(cfg, ops=cpu_ops())` and `EMatch(cfg, ops=Ops())`, run in alternating order each round."]
    if "cpu_ops_remat" in cols:
        lines[-1] += (" The `model.remat=auto` column is a third model, `cpu_ops()` with the policy `remat=auto` "
                      "picks for the crop and batch, in the same rounds.")
    if doc.get("memory"):
        from bench import memory

        lines += ["", "## Memory", "", *memory.table(doc["memory"]["rows"]), "",
                  "Peak resident set (`VmHWM`) of a fresh process per cell that builds, compiles and calls the step "
                  "8 times (`--calls`); in brackets XLA's temporary bytes of the compiled program (`memory_analysis`). Command: "
                  f"`{doc['memory']['command']}`."]
    return "\n".join(lines) + "\n"


def memory_rows(source: str, quick: bool, isa: str = "auto", release: tuple[str, str] | None = None) -> dict:
    """``{"rows", "command"}`` of the memory table: ``benchmarks.py memory`` run now (``source='run'``, in a
    subprocess; its children are fresh processes; ``release``: ``(python, src)`` adds the release's column) or
    read from its saved JSON output."""
    if source != "run":
        doc = json.loads(Path(source).read_text())
        return {"rows": doc["rows"], "command": doc.get("command", f"python experiments/benchmarks.py memory ({source})")}
    argv = (["--quick"] if quick else []) + (["--isa", isa] if isa != "auto" else [])
    if release and not quick:
        argv += ["--release-python", release[0], "--release-src", release[1]]
    p = subprocess.run([sys.executable, str(EXP / "benchmarks.py"), "memory", *argv], capture_output=True, text=True)
    if p.returncode != 0:
        _log(f"benchmarks.py memory failed: {(p.stderr.strip().splitlines() or ['?'])[-1]}")
        return {"rows": [], "command": "python experiments/benchmarks.py memory " + shlex.join(argv)}
    return {"rows": json.loads(p.stdout)["rows"], "command": "python experiments/benchmarks.py memory " + shlex.join(argv)}


# ------------------------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, metavar="PAGE.md", help="markdown page to write")
    ap.add_argument("--quick", action="store_true", help="smoke run: tiny model at 64x96, 64k events, 2 rounds")
    ap.add_argument("--rounds", type=int, default=None, help="interleaved rounds (default 5; quick: 2)")
    ap.add_argument("--release-src", metavar="DIR", help="checkout of BIT-Vision/EMatch: also time the release")
    ap.add_argument("--release-python", metavar="PY", default=sys.executable,
                    help="python with torch for bench/release.py (default: this one)")
    ap.add_argument("--isa", default="auto", choices=("auto", "avx2", "avx512f"),
                    help="instruction set of the native kernels (CpuOptions.isa): avx2 gives an AVX-512 host's AVX2 "
                         "figures")
    ap.add_argument("--remat", choices=("none", "auto"), default="none",
                    help="auto: also the train step of cpu_ops() with model.remat=auto, in the same rounds")
    ap.add_argument("--rows", default=",".join(ROWS), help=f"comma-separated subset of {', '.join(ROWS)}")
    ap.add_argument("--memory", nargs="?", const="run", metavar="MEMORY.json",
                    help="add the memory table: 'benchmarks.py memory' run now (a fresh process per cell, after the "
                         "timed rounds), or the JSON an earlier 'benchmarks.py memory' printed")
    args = ap.parse_args(argv)
    rows = tuple(r for r in args.rows.split(",") if r)
    if not rows or set(rows) - set(ROWS):
        ap.error(f"--rows: choose from {', '.join(ROWS)}")
    sz = sizes(args.quick)
    rounds = args.rounds or sz["rounds"]

    import jax

    from bench.model import random_params
    from ematch_jax.data.voxel import voxel_backend
    from ematch_jax.kernels import cpu_ops
    from ematch_jax.kernels.options import CpuOptions
    from ematch_jax.model import Ops, get_config

    on_cpu = jax.default_backend() == "cpu"
    ops, cpu_error = {"xla": Ops()}, None
    if not on_cpu:
        cpu_error = f"JAX's backend is {jax.default_backend()}: the native kernels are CPU kernels"
    else:
        try:
            ops["cpu_ops"] = cpu_ops(CpuOptions(isa=args.isa))
            if args.remat == "auto":
                ops["cpu_ops_remat"] = ops["cpu_ops"]
        except RuntimeError as e:  # no AVX-512F / AVX2 + FMA, no compiler, a failed build: XLA's column only
            cpu_error = str(e)
    variants = tuple(v for v in VARIANTS if v in ops)
    overrides = {"cpu_ops_remat": {"remat": "auto"}}
    if cpu_error:
        _log(f"no cpu_ops column: {cpu_error}")
    backends = {"cpu_ops": voxel_backend(), "xla": "xla"}
    labels = row_labels(sz)
    t_setup = time.perf_counter()
    runners: dict = {key: {} for key in rows}
    h, w, b = sz["voxel_grid"]
    setup = {}

    def prepare(key: str, v: str, make) -> None:
        t0 = time.perf_counter()
        runners[key][v] = make()
        setup[f"{key}/{v}"] = round(time.perf_counter() - t0, 1)
        _log(f"{key} ({v}) compiled and warmed in {setup[f'{key}/{v}']:.1f} s")

    def measures(v: str, key: str) -> bool:
        return key in rows and key in VARIANT_ROWS.get(v, ROWS)

    for v in variants:
        if measures(v, "voxels"):
            prepare("voxels", v, lambda: voxel_runner(sz["events"], h, w, b, backends[v], sz["voxel_calls"]))
    cfg = get_config(sz["preset"])
    params = random_params(cfg)
    for task in ("flow", "disparity"):
        for v in variants:
            if measures(v, f"infer_{task}"):
                prepare(f"infer_{task}", v, lambda: inference_runner(cfg, params, ops[v], task, *sz["infer"]))
            if measures(v, f"train_{task}"):
                prepare(f"train_{task}", v, lambda: train_runner(sz["preset"], ops[v], task, *sz["train"],
                                                                 overrides.get(v)))
    setup_s = time.perf_counter() - t_setup

    times = {key: {v: [] for v in variants if measures(v, key)} for key in rows}
    release_times = {key: [] for key in rows if key != "voxels"}
    release_info = None
    for r in range(rounds):
        order = variants if r % 2 == 0 else tuple(reversed(variants))
        for key in rows:
            for v in (v for v in order if measures(v, key)):
                times[key][v].append(runners[key][v]())
        msg = ", ".join(f"{key} " + "/".join(f"{t[-1]:.3g}" for t in times[key].values()) for key in rows)
        _log(f"round {r + 1}/{rounds} ({'/'.join(variants)} s): {msg}")
        if args.release_src:
            rel = release_round(args.release_python, args.release_src, sz)
            if rel:
                release_info = rel.pop("_info")
                for key, t in rel.items():
                    if key in release_times:
                        release_times[key].append(t)
                _log(f"round {r + 1}/{rounds} release (s): " + ", ".join(f"{k} {t:.3g}" for k, t in rel.items()))

    doc = {
        "benchmark": "performance",
        "command": "python experiments/benchmarks.py performance " + shlex.join(argv),
        "quick": args.quick,
        "rounds": rounds,
        "variants": list(variants),
        "isa": args.isa,
        "order": "each round runs every row once per variant, the variants' order alternating between rounds",
        "sizes": {k: list(v) if isinstance(v, tuple) else v for k, v in sz.items() if k != "rounds"},
        "machine": machine_info(ops.get("cpu_ops"), cpu_error),
        "setup_s": round(setup_s, 1),
        "setup_s_per_row": setup,
        "release": (dict(release_info, src=args.release_src, python=args.release_python)
                    if args.release_src and release_info else None),
        "rows": {},
    }
    if args.release_src and not release_info:
        doc["release_error"] = "bench/release.py failed in every round (see stderr)"
    for key in rows:
        row = {"label": labels[key]}
        for v in VARIANTS:
            row[v] = summarise(times[key].get(v, []))
        row["release"] = summarise(release_times.get(key, [])) if args.release_src else None
        doc["rows"][key] = row
    if "voxels" in doc["rows"]:
        doc["rows"]["voxels"]["backends"] = backends
    if args.memory:
        doc["memory"] = memory_rows(args.memory, args.quick, args.isa,
                                    (args.release_python, args.release_src) if args.release_src else None)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(page(doc))
    doc["out"] = str(args.out)
    print(json.dumps(doc, indent=2))
    return 0


