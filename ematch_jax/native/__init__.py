"""Native CPU kernels for XLA's typed FFI (``jax.ffi``): small C++ sources (x86-64, AVX-512 or AVX2) next to
this file, compiled on first use with the machine's C++ compiler into one shared library.

=========================  ===============================================  ==========================================
source                     handler, registered as                           called from
=========================  ===============================================  ==========================================
``conv_weight_grad.cc``    ``EmatchConvWeightGradF32``,                     :mod:`ematch_jax.model.conv_weight_grad_cpu`
                           ``ematch_jax_conv_weight_grad_f32``
``local_correlation.cc``   ``EmatchLocalCorrelationF32`` and its backward,  :mod:`ematch_jax.correlation`
                           ``ematch_jax_local_correlation_f32`` (``_bwd``)
``attention.cc``           ``EmatchAttentionF32`` and its backward,         :mod:`ematch_jax.model.attention`
                           ``ematch_jax_attention_f32`` (``_bwd``)
``dense.cc``               ``EmatchDenseF32``, ``ematch_jax_dense_f32``     :mod:`ematch_jax.model.layers` (input gradients)
``winograd.cc``            ``EmatchWinogradInputF32``,                      :mod:`ematch_jax.winograd`
                           ``EmatchWinogradOutputTransposeF32``:
                           ``ematch_jax_winograd_input_f32``,
                           ``ematch_jax_winograd_output_transpose_f32``
``matmul_tn.cc``           ``EmatchMatmulTnF32``,                           :mod:`ematch_jax.model.conv_weight_grad_cpu`
                           ``ematch_jax_matmul_tn_f32``                     (1x1 and Winograd weight gradients)
=========================  ===============================================  ==========================================

``parallel.h``: the thread-pool loop the kernels share; ``simd.h``: the vector operations they are
written in, for either instruction set; ``tiles.h``: the register-tile shape and scratch buffers
they share, and the products of ``attention.cc`` and ``dense.cc``.

Instruction set: the best of :data:`INSTRUCTION_SETS` that this CPU has (``/proc/cpuinfo``):
AVX-512F (16 lanes, 32 registers: 6 x 64 tiles) or else AVX2 with FMA (8 lanes, 16 registers: 6 x 16
tiles), or the one ``EMATCH_JAX_NATIVE_ISA`` names (``avx512f`` or ``avx2``; e.g. to test the AVX2
build on an AVX-512 machine). The two builds agree to rounding: each product's output is the same
sequence of multiply-adds, but sums across vector lanes are reduced in another order.

Build: ``c++ -O3 -std=c++17 -shared -fPIC`` and the set's flags (``-mavx512f -mfma`` or ``-mavx2 -mfma``)
with jaxlib's FFI headers, into
``$EMATCH_JAX_CACHE`` (default ``~/.cache/ematch_jax``; a folder under the temporary folder where
that cannot be made) under a name that hashes the sources, the flags and the jaxlib version, so a
changed source or a new jaxlib builds afresh; a finished library is renamed into place, so
concurrent first uses never load a half-written file. About 10 s, once.

:func:`available` is False (and the callers keep XLA's own programs) where the CPU has neither set,
where no compiler or header is found, where the build fails (a warning says why, once), or where the
environment sets ``EMATCH_JAX_NATIVE=0``. Every kernel sums in a fixed order whatever the thread
count (the same inputs give the same bits); its other threads are tasks on XLA's own CPU thread pool.

The functions that call them define their derivatives with ``jax.custom_vjp``: reverse mode
(``jax.grad``, ``jax.vjp``) works as with XLA's programs; for forward mode (``jax.jvp``,
``jax.jacfwd``) trace inside :func:`disabled` (or set ``EMATCH_JAX_NATIVE=0``).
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

__all__ = ["available", "build_flags", "disabled", "instruction_set", "library_path", "loaded_instruction_set",
           "unavailable_reason", "INSTRUCTION_SETS", "SOURCES", "TARGETS"]

SOURCES = tuple(Path(__file__).with_name(name) for name in (
    "conv_weight_grad.cc", "local_correlation.cc", "attention.cc", "dense.cc", "winograd.cc", "matmul_tn.cc"))
HEADERS = tuple(Path(__file__).with_name(name) for name in ("parallel.h", "simd.h", "tiles.h"))
#: FFI target name -> the library's handler symbol
TARGETS = {
    "ematch_jax_conv_weight_grad_f32": "EmatchConvWeightGradF32",
    "ematch_jax_local_correlation_f32": "EmatchLocalCorrelationF32",
    "ematch_jax_local_correlation_bwd_f32": "EmatchLocalCorrelationBwdF32",
    "ematch_jax_attention_f32": "EmatchAttentionF32",
    "ematch_jax_attention_bwd_f32": "EmatchAttentionBwdF32",
    "ematch_jax_dense_f32": "EmatchDenseF32",
    "ematch_jax_winograd_input_f32": "EmatchWinogradInputF32",
    "ematch_jax_winograd_output_transpose_f32": "EmatchWinogradOutputTransposeF32",
    "ematch_jax_matmul_tn_f32": "EmatchMatmulTnF32",
}
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC")
#: instruction set -> (the CPU flags it needs, in /proc/cpuinfo; its compiler flags), best first
INSTRUCTION_SETS = {
    "avx512f": (("avx512f", "fma"), ("-mavx512f", "-mfma")),
    "avx2": (("avx2", "fma"), ("-mavx2", "-mfma")),
}

_LOCK = threading.Lock()
_STATE: dict = {}  # "lib": the loaded library, "error": why it is unavailable
_DISABLED = threading.local()  # .depth > 0 inside `with disabled():`


def _cpu_flags() -> frozenset:
    """This CPU's feature flags (``/proc/cpuinfo``); empty off x86-64 or where that cannot be read."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return frozenset()
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.split(":", 1)[-1].split())
    except OSError:
        pass
    return frozenset()


def instruction_set() -> str | None:
    """The instruction set the kernels are built for here: ``EMATCH_JAX_NATIVE_ISA`` if set (it must be
    one of :data:`INSTRUCTION_SETS`, and this CPU must have it), else the best this CPU has; None if
    it has none of them. Raises ``ValueError`` for an unknown name."""
    cpu = _cpu_flags()
    asked = os.environ.get("EMATCH_JAX_NATIVE_ISA", "").strip().lower()
    if asked:
        if asked not in INSTRUCTION_SETS:
            raise ValueError(f"EMATCH_JAX_NATIVE_ISA={asked!r}: expected one of {', '.join(INSTRUCTION_SETS)}")
        return asked if set(INSTRUCTION_SETS[asked][0]) <= cpu else None
    for name, (needs, _) in INSTRUCTION_SETS.items():
        if set(needs) <= cpu:
            return name
    return None


def build_flags(isa: str) -> tuple:
    """The compiler flags of the build for ``isa`` (a key of :data:`INSTRUCTION_SETS`)."""
    return FLAGS + INSTRUCTION_SETS[isa][1]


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


def library_path(isa: str | None = None) -> Path:
    """Where the compiled library for these sources, the flags of ``isa`` (default: :func:`instruction_set`,
    or AVX-512F where there is none) and this jaxlib lives (built or not)."""
    import jaxlib

    isa = isa or instruction_set() or "avx512f"
    digest = hashlib.sha256()
    for source in SOURCES + HEADERS:
        digest.update(source.name.encode())
        digest.update(source.read_bytes())
    digest.update(" ".join(build_flags(isa)).encode())
    digest.update(getattr(jaxlib, "__version__", "?").encode())
    return _cache_dir() / f"ematch_native-{isa}-{digest.hexdigest()[:16]}.so"


def _build(target: Path, isa: str) -> None:
    import jax.ffi

    cxx = _compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX, or install g++)")
    include = jax.ffi.include_dir()
    fd, tmp = tempfile.mkstemp(prefix=target.stem + ".", suffix=".tmp", dir=target.parent)
    os.close(fd)
    try:
        cmd = [cxx, *build_flags(isa), "-I", include, *map(str, SOURCES), "-o", tmp]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if done.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stderr[-2000:]}")
        os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load():
    """The loaded library, with its handlers registered as :data:`TARGETS`; raises why not."""
    if os.environ.get("EMATCH_JAX_NATIVE", "1") == "0":
        raise RuntimeError("disabled by EMATCH_JAX_NATIVE=0")
    isa = instruction_set()
    if isa is None:
        asked = os.environ.get("EMATCH_JAX_NATIVE_ISA", "").strip()
        raise RuntimeError(f"this CPU lacks EMATCH_JAX_NATIVE_ISA={asked}" if asked else
                           "this CPU has neither AVX-512F nor AVX2 with FMA")
    for source in SOURCES + HEADERS:
        if not source.is_file():
            raise RuntimeError(f"{source} is missing")
    import jax

    path = library_path(isa)
    if not path.is_file():
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError:  # no writable cache folder: a per-user one under the temporary folder
            path = Path(tempfile.gettempdir()) / f"ematch_jax-{os.getuid()}" / path.name
            path.parent.mkdir(parents=True, exist_ok=True)
        if not path.is_file():
            _build(path, isa)
    lib = ctypes.cdll.LoadLibrary(str(path))
    _STATE["isa"] = isa
    for target, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
    return lib


@contextlib.contextmanager
def disabled():
    """Within this block (on this thread) :func:`available` is False: programs traced here are XLA's own.
    XLA's cost analysis counts no FLOPs in a custom call, so FLOP counts are taken from a program
    traced like this (``experiments/_bench.py``); also an A/B switch."""
    _DISABLED.depth = getattr(_DISABLED, "depth", 0) + 1
    try:
        yield
    finally:
        _DISABLED.depth -= 1


def available() -> bool:
    """Whether the native kernels can run here (builds and registers them on the first call)."""
    if getattr(_DISABLED, "depth", 0) > 0:
        return False
    with _LOCK:
        if "lib" not in _STATE and "error" not in _STATE:
            try:
                _STATE["lib"] = _load()
            except Exception as e:  # noqa: BLE001 - any failure means XLA's own programs are used
                _STATE["error"] = f"{type(e).__name__}: {e}"
                if os.environ.get("EMATCH_JAX_NATIVE", "1") != "0" and _supported_cpu():
                    warnings.warn(f"ematch_jax/native: the native CPU kernels are not used ({_STATE['error']})",
                                  RuntimeWarning, stacklevel=2)
        return "lib" in _STATE


def _supported_cpu() -> bool:
    """Whether this CPU has an instruction set the kernels are written for, so that their absence is worth
    a warning (also True for a bad ``EMATCH_JAX_NATIVE_ISA``, which the warning then names)."""
    try:
        return instruction_set() is not None
    except ValueError:
        return True


def loaded_instruction_set() -> str | None:
    """The instruction set of the loaded library (None while :func:`available` is False or not asked)."""
    return _STATE.get("isa") if "lib" in _STATE else None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None if it is True or was not asked yet)."""
    return _STATE.get("error")
