"""Weight gradients of float32 NHWC convolutions on x86-64 CPUs: a small C++ kernel (AVX-512) that XLA
calls through its typed FFI (``jax.ffi``), compiled on first use with the machine's C++ compiler.

Why: XLA:CPU's own weight-gradient convolution is slow (one core, 20-40 GFLOP/s at the paper model's
training shapes), and the per-tap GEMMs of :func:`ematch_jax.model.layers.conv_weight_grad_taps` only
help wide stride-1 layers. Measured on 2 cores, float32, median of 7 (``python
experiments/bench_conv_grad.py``, 2026-12-15):

=====================================  =======  =========  ===========
weight gradient                        XLA      taps       this kernel
=====================================  =======  =========  ===========
3x3 64 -> 32 at 2x144x192              69 ms    80 ms      10.9 ms
3x3 32 -> 32 at 2x144x192              36 ms    35 ms      5.6 ms
3x3 48 -> 48 at 2x144x192              147 ms   74 ms      12.1 ms
3x3 64 -> 48, stride 2, at 2x144x192   45 ms    -          4.3 ms
7x7 16 -> 64, stride 2, at 2x288x384   161 ms   -          26 ms
3x3 96 -> 96 at 2x72x96                69 ms    30 ms      11 ms
3x3 384 -> 256 at 1x72x96              276 ms   94 ms      69 ms
3x3 256 -> 126 at 1x72x96              131 ms   46 ms      28 ms
=====================================  =======  =========  ===========

(145-216 GFLOP/s for all but the 2-channel output layers; this machine's matmul peak is about 200.)

The kernel (``conv_weight_grad.cc``, next to this file) sums in a fixed order whatever the thread
count: the same inputs give the same bits. Its other threads are tasks on XLA's own CPU thread pool.

Build: ``c++ -O3 -std=c++17 -mavx512f -mfma -shared -fPIC`` with jaxlib's FFI headers, into
``$EMATCH_JAX_CACHE`` (default ``~/.cache/ematch_jax``; a folder under the temporary folder where
that cannot be made) under a name that hashes the source, the flags and the jaxlib version, so a
changed source or a new jaxlib builds afresh; a finished library is renamed into place, so
concurrent first uses never load a half-written file. About 6 s, once.

:func:`available` is False (and the callers keep XLA's own gradient) where the CPU lacks AVX-512F,
where no compiler or header is found, where the build fails (a warning says why, once), or where the
environment sets ``EMATCH_JAX_NATIVE=0``.
"""
from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import numpy as np

__all__ = ["available", "conv_weight_grad", "disabled", "library_path", "unavailable_reason", "TARGET"]

TARGET = "ematch_jax_conv_weight_grad_f32"
SOURCE = Path(__file__).with_name("conv_weight_grad.cc")
FLAGS = ("-O3", "-std=c++17", "-mavx512f", "-mfma", "-shared", "-fPIC")
ROWS = 0  # output rows per band, 0: the kernel's choice (1-4, so that a band's x rows stay in L2)
THREADS = 16  # at most this many threads (the caller's and XLA's pool threads) per call

_LOCK = threading.Lock()
_STATE: dict = {}  # "lib": the loaded library, "error": why it is unavailable
_DISABLED = threading.local()  # .depth > 0 inside `with disabled():`


def _cpu_has_avx512f() -> bool:
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx512f" in line.split()
    except OSError:
        return False
    return False


def _cache_dir() -> Path:
    root = os.environ.get("EMATCH_JAX_CACHE") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache"), "ematch_jax")
    return Path(root)


def _compiler() -> str | None:
    for name in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        found = shutil.which(name) if name else None
        if found:
            return found
    return None


def library_path() -> Path:
    """Where the compiled kernel for this source, these flags and this jaxlib lives (built or not)."""
    import jaxlib

    digest = hashlib.sha256()
    digest.update(SOURCE.read_bytes())
    digest.update(" ".join(FLAGS).encode())
    digest.update(getattr(jaxlib, "__version__", "?").encode())
    return _cache_dir() / f"conv_weight_grad-{digest.hexdigest()[:16]}.so"


def _build(target: Path) -> None:
    import jax.ffi

    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX, or install g++)")
    include = jax.ffi.include_dir()
    fd, tmp = tempfile.mkstemp(prefix=target.stem + ".", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        cmd = [cxx, *FLAGS, "-I", include, str(SOURCE), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load():
    """The loaded library, with its handler registered as :data:`TARGET`; raises why not."""
    if os.environ.get("EMATCH_JAX_NATIVE", "1") == "0":
        raise RuntimeError("disabled by EMATCH_JAX_NATIVE=0")
    if not _cpu_has_avx512f():
        raise RuntimeError("this CPU has no AVX-512F")
    if not SOURCE.is_file():
        raise RuntimeError(f"{SOURCE} is missing")
    import jax

    path = library_path()
    if not path.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError:  # no writable cache folder: a per-user one under the temporary folder
            path = Path(tempfile.gettempdir()) / f"ematch_jax-{os.getuid()}" / path.name
            path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file():
            _build(path)
    lib = ctypes.cdll.LoadLibrary(str(path))
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.EmatchConvWeightGradF32), platform="cpu")
    return lib


@contextlib.contextmanager
def disabled():
    """Within this block (on this thread) :func:`available` is False: programs traced here take XLA's own
    weight gradients. XLA's cost analysis counts no FLOPs in a custom call, so FLOP counts are taken
    from a program traced like this (``experiments/_bench.py``); also an A/B switch."""
    _DISABLED.depth = getattr(_DISABLED, "depth", 0) + 1
    try:
        yield
    finally:
        _DISABLED.depth -= 1


def available() -> bool:
    """Whether :func:`conv_weight_grad` can run here (builds and registers the kernel on the first call)."""
    if getattr(_DISABLED, "depth", 0) > 0:
        return False
    with _LOCK:
        if "lib" not in _STATE and "error" not in _STATE:
            try:
                _STATE["lib"] = _load()
            except Exception as e:  # noqa: BLE001 - any failure means XLA's own gradient is used
                _STATE["error"] = f"{type(e).__name__}: {e}"
                if os.environ.get("EMATCH_JAX_NATIVE", "1") != "0" and _cpu_has_avx512f():
                    warnings.warn(f"ematch_jax/model/conv_weight_grad_cpu.py: the native weight-gradient "
                                  f"kernel is not used ({_STATE['error']})", RuntimeWarning, stacklevel=2)
        return "lib" in _STATE


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None if it is True or was not asked yet)."""
    return _STATE.get("error")


def conv_weight_grad(x, dy, kernel_hw: tuple, strides: tuple, padding: tuple):
    """The weight gradient of ``lax.conv_general_dilated(x, w, strides, padding, ("NHWC", "HWIO", "NHWC"))``.

    Args:
      x: ``(N, H, W, Ci)`` float32.
      dy: ``(N, Ho, Wo, Co)`` float32, the cotangent of the convolution's output.
      kernel_hw: ``(kh, kw)``.
      strides: ``(sh, sw)``.
      padding: ``((ph, ph), (pw, pw))``, symmetric, with ``Ho = (H + 2 ph - kh) // sh + 1`` (same for W).

    Returns:
      ``(kh, kw, Ci, Co)`` float32. Needs :func:`available`; CPU only (an XLA custom call).
    """
    import jax

    n, h, w, ci = x.shape
    co = dy.shape[-1]
    kh, kw = kernel_hw
    (ph, ph2), (pw, pw2) = padding
    sh, sw = strides
    ho, wo = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
    if (ph, pw) != (ph2, pw2) or dy.shape != (n, ho, wo, co) or x.dtype != np.float32 or dy.dtype != np.float32:
        raise ValueError(f"ematch_jax/model/conv_weight_grad_cpu.py: conv_weight_grad needs float32 x (N, H, W, Ci), "
                         f"dy (N, Ho, Wo, Co) and symmetric padding; got x {x.shape} {x.dtype}, dy {dy.shape} "
                         f"{dy.dtype}, kernel {kernel_hw}, strides {strides}, padding {padding}")
    if not available():
        raise RuntimeError(f"ematch_jax/model/conv_weight_grad_cpu.py: kernel not available ({unavailable_reason()})")
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((kh, kw, ci, co), np.float32), vmap_method="sequential")
    return call(x, dy, sh=np.int64(sh), sw=np.int64(sw), ph=np.int64(ph), pw=np.int64(pw),
                rows=np.int64(ROWS), threads=np.int64(THREADS))
