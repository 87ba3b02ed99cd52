"""Small timing helpers shared by the micro-benchmarks in this folder.

Importing it applies :func:`ematch_jax.kernels.host_memory.keep_freed_memory` (before JAX's first computation),
as the command-line tools do, so that benchmarks time what users run.
"""
from __future__ import annotations

import time

from ematch_jax.kernels.host_memory import keep_freed_memory

keep_freed_memory()

import jax
import numpy as np


def native_isa(ops) -> str | None:
    """The instruction set the native kernels of ``ops`` (an ``Ops``) run with; None: XLA's own programs."""
    for field in ("attention", "conv", "correlation"):
        options = getattr(getattr(ops, field, None), "options", None)
        if options is not None:
            return getattr(options, "isa", None)
    return None


def device_peak_bytes() -> int | None:
    """The default device's peak bytes in use so far (``memory_stats()['peak_bytes_in_use']``: GPUs, TPUs), or
    None where the backend keeps no such count (XLA:CPU)."""
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - not every backend implements it
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def temp_mib(fn, args):
    """XLA's temporary buffer size of the compiled ``fn`` (MiB), where the backend reports it."""
    try:
        return round(fn.lower(*args).compile().memory_analysis().temp_size_in_bytes / 2 ** 20, 1)
    except Exception:  # noqa: BLE001 - not every backend implements memory_analysis
        return None


def timed(fn, args, repeat):
    """Median wall time of ``fn(*args)`` in milliseconds, after one call that compiles."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def host_cpu_jiffies() -> tuple[int, int] | None:
    """``(steal, total)`` CPU jiffies of the whole machine from ``/proc/stat`` (Linux), else None.

    Steal is time the hypervisor gave this VM's virtual CPUs to someone else: on a shared cloud
    machine it is the part of a slow run that no change to the code can explain.
    """
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if not fields or fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(x) for x in fields[1:]]
    return ticks[7], sum(ticks[:8])  # user nice system idle iowait irq softirq steal (guest is in user)


def steal_fraction(before, after) -> float | None:
    """Share of all CPU time between two :func:`host_cpu_jiffies` readings that was stolen (0..1)."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return round((after[0] - before[0]) / (after[1] - before[1]), 3)


def loop_free_flops(lower) -> float | None:
    """FLOPs of a computation as XLA's cost analysis counts them, from ``lower()``: the ``jax.stages.Lowered``
    of the same computation built with ``Ops()`` (plain XLA). The CPU kernels' custom calls count no FLOPs
    and the CPU attention's query chunks run in a loop whose body the analysis counts once; the XLA form has
    neither and the same arithmetic, so its count is the true one. None where the backend has no cost analysis.
    """
    try:
        ca = lower().cost_analysis()
    except Exception:  # noqa: BLE001 - not every backend implements cost_analysis
        return None
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca["flops"]) if ca and "flops" in ca else None


def profile_once(compiled, args, trace_dir: str, top: int = 15, hlo_text: str | None = None) -> dict:
    """Run ``compiled(*args)`` once under ``jax.profiler.trace`` and sum op time per model stage.

    ``compiled``: a ``jax.stages.Compiled`` or any callable, then with ``hlo_text`` (the compiled
    program's ``as_text()``, which maps the trace's op names to their ``op_name``).

    Stages are the ``jax.named_scope`` names the model puts on its ops
    (``ematch_jax.model.ematch.STAGES``), split into forward and backward (``transpose(...)`` in the
    op name); ops outside every stage count as ``other``. Returns stage seconds, their shares and
    the ``top`` most expensive ops with their ``op_name``. Op time is summed over threads (parallel
    ops overlap), so the total can exceed the wall time. The compiled HLO is written to
    ``trace_dir/compiled_hlo.txt``.
    """
    import collections
    import glob
    import gzip
    import json
    import os
    import re

    from ematch_jax.model.ematch import STAGES

    names = {}
    hlo_text = hlo_text if hlo_text is not None else compiled.as_text()
    os.makedirs(trace_dir, exist_ok=True)
    with open(os.path.join(trace_dir, "compiled_hlo.txt"), "w") as fh:  # to look ops of the trace up
        fh.write(hlo_text)
    for line in hlo_text.splitlines():
        m = re.match(r"\s*(?:ROOT )?%?([\w.\-]+) = .*op_name=\"([^\"]*)\"", line)
        if m:
            names[m.group(1)] = m.group(2)
    t0 = time.perf_counter()
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        jax.block_until_ready(compiled(*args))
    wall = time.perf_counter() - t0
    files = sorted(glob.glob(f"{trace_dir}/**/perfetto_trace.json.gz", recursive=True), key=os.path.getmtime)
    if not files:
        return {"error": f"no perfetto trace written under {trace_dir}"}
    with gzip.open(files[-1]) as fh:
        doc = json.load(fh)
    events = doc["traceEvents"] if isinstance(doc, dict) else doc
    stage_re = re.compile(r"\b(" + "|".join(STAGES) + r")\b")
    per_stage, per_op = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") != "X" or name not in names or re.match(r"(while|conditional|call)\b", name):
            continue
        dur = e.get("dur", 0) / 1e6
        op_name = names[name]
        m = stage_re.search(op_name)
        direction = "bwd" if "transpose(" in op_name else "fwd"
        per_stage[f"{m.group(1) if m else 'other'}:{direction}"] += dur
        per_op[f"{name} [{op_name[-90:]}]"] += dur
    total = sum(per_stage.values())
    return {
        "wall_s_with_tracing": round(wall, 3),
        "op_seconds_total": round(total, 3),
        "note": "op time summed over threads (parallel ops overlap)",
        "stages_s": {k: round(v, 3) for k, v in per_stage.most_common()},
        "stages_share": {k: round(v / total, 3) for k, v in per_stage.most_common()} if total else {},
        "top_ops_s": {k: round(v, 4) for k, v in per_op.most_common(top)},
        "trace": files[-1],
    }


def matmul_probe(n: int = 2048, repeats: int = 3):
    """A callable returning this machine's fp32 matmul FLOP/s at the moment it is called: a jitted
    ``(n, n) @ (n, n)`` (``2 n^3`` FLOPs), median of ``repeats`` runs (about 0.1 s each at 2048 on 2
    cores). Compiled and warmed here."""
    import statistics

    import jax.numpy as jnp

    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), jnp.float32)
    b = jax.random.normal(kb, (n, n), jnp.float32)
    f = jax.jit(lambda x, y: jnp.dot(x, y, precision=jax.lax.Precision.HIGHEST))
    f(a, b).block_until_ready()

    def probe() -> float:
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            f(a, b).block_until_ready()
            times.append(time.perf_counter() - t0)
        return 2.0 * n ** 3 / statistics.median(times)

    return probe


def timed_between_probes(fn, repeats: int, probe) -> dict:
    """Run ``fn()`` ``repeats`` times with ``probe()`` (a :func:`matmul_probe`) before the first run and
    after every run. On a shared machine whose speed drifts by tens of percent from minute to minute,
    the mean of the two probes either side of a run is the matmul speed the run itself had.

    Returns ``times_s`` (per run), ``probes_flops_per_s`` (``repeats + 1`` readings) and
    ``peak_around_run_flops_per_s`` (per run, the mean of its two neighbouring readings).
    """
    probes = [probe()]
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
        probes.append(probe())
    return {"times_s": times, "probes_flops_per_s": probes, "peak_around_run_flops_per_s": peaks_around(probes)}


def peaks_around(probes: list) -> list:
    """For probes taken before a first run and after each run: per run, the mean of its two neighbours."""
    return [(probes[i] + probes[i + 1]) / 2 for i in range(len(probes) - 1)]


def ratio_to_adjacent_peak(flops: float, timed: dict) -> dict:
    """For :func:`timed_between_probes`' runs of a computation of ``flops``: each run's time over the
    time ``flops`` takes at the matmul speed probed around that run, and their median (the
    benchmark's "time over FLOPs / peak" with the peak measured where the run was)."""
    import statistics

    per_run = [t * p / flops for t, p in zip(timed["times_s"], timed["peak_around_run_flops_per_s"])]
    return {"per_run": [round(r, 4) for r in per_run], "median": statistics.median(per_run)}


def micro_args(doc: str, argv, *, repeats: int = 7, name: str = "repeats"):
    """The micro-benchmarks' command line: ``--<name> N`` (default ``repeats``) and ``--quick`` (2 of them)."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument(f"--{name}", type=int, default=repeats)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        setattr(args, name, 2)
    return args


def kernels_here() -> tuple[str | None, str | None]:
    """``(why the CPU kernels cannot run here or None, the instruction set they are built for here)``."""
    from ematch_jax.kernels import cpu_ops_unavailable_reason
    from ematch_jax.kernels.native import instruction_set

    return cpu_ops_unavailable_reason(), instruction_set("auto")


def emit(doc: dict, out: str | None = None) -> int:
    """Print ``doc`` as indented JSON (and write it to ``out`` when given); returns 0 (an exit status)."""
    import json
    from pathlib import Path

    text = json.dumps(doc, indent=2)
    print(text)
    if out:
        Path(out).write_text(text + "\n")
    return 0
