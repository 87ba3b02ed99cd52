"""Small timing helpers shared by the micro-benchmarks in this folder."""
from __future__ import annotations

import time

import jax
import numpy as np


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
