"""Intel MKL's vector math (VML) sine and cosine in float32, loaded with ctypes when available.

PyTorch's CPU ``sin`` / ``cos`` on float32 tensors call MKL's ``vmsSin`` / ``vmsCos`` in high-accuracy
mode (``VML_HA``); the release's position-encoding tables are made with them. Calling the same
library reproduces those tables bit for bit (checked against torch 2.13 on an AVX-512 CPU: every one
of 35k table entries equal), which correctly rounded trigonometry does not (1 ulp off in ~4% of the
entries). The library comes from the ``mkl`` pip package (``pip install 'ematch-jax[mkl]'``) or from
``$EMATCH_MKL_RT`` (path of ``libmkl_rt``); nothing else in ematch-jax needs it.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import glob
import os
import site
import sys

import numpy as np

__all__ = ["mkl_available", "vml_sin_cos_f32", "MKLUnavailableError"]

_VML_HA = 0x2               # high accuracy (PyTorch's mode)
_VML_ERRMODE_IGNORE = 0x100
_MKL_THREADING_SEQUENTIAL = 1


class MKLUnavailableError(RuntimeError):
    pass


def _candidates() -> list[str]:
    env = os.environ.get("EMATCH_MKL_RT")
    if env:
        return [env]
    names = ("libmkl_rt.so*", "libmkl_rt*.dylib", "mkl_rt*.dll")
    dirs = [os.path.join(p, sub) for p in dict.fromkeys((sys.prefix, sys.base_prefix, getattr(site, "USER_BASE", None))) if p
            for sub in ("lib", "Library/bin", "bin")]
    dirs += [d for d in os.environ.get("LD_LIBRARY_PATH", "").split(os.pathsep) if d]
    found = [f for d in dirs for n in names for f in sorted(glob.glob(os.path.join(d, n)))]
    lib = ctypes.util.find_library("mkl_rt")
    return found + ([lib] if lib else [])


@functools.lru_cache(maxsize=1)
def _load():
    """The loaded ``mkl_rt`` and a message; ``(None, why)`` when it cannot be loaded."""
    tried = []
    for path in _candidates():
        try:
            lib = ctypes.CDLL(path)
            lib.vmsSin.argtypes = lib.vmsCos.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p,
                                                         ctypes.c_int64]
            lib.vmsSin.restype = lib.vmsCos.restype = None
        except (OSError, AttributeError) as e:
            tried.append(f"{path}: {e}")
            continue
        try:  # no OpenMP runtime for a few thousand sines; must precede any other MKL call
            lib.MKL_Set_Threading_Layer.argtypes = [ctypes.c_int]
            lib.MKL_Set_Threading_Layer(_MKL_THREADING_SEQUENTIAL)
        except AttributeError:
            pass
        return lib, path
    where = "; ".join(tried) if tried else "no libmkl_rt found (pip install mkl, or set EMATCH_MKL_RT)"
    return None, where


def mkl_available() -> bool:
    return _load()[0] is not None


def vml_sin_cos_f32(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sin(x), cos(x))`` of a float32 array with MKL VML in high-accuracy mode, as PyTorch on CPU.

    Args:
      x: float32 array of any shape (at most 2**31 - 1 entries).

    Returns:
      Two float32 arrays of ``x``'s shape.

    Raises:
      MKLUnavailableError: MKL cannot be loaded (the message says where it looked).
    """
    lib, where = _load()
    if lib is None:
        raise MKLUnavailableError(f"MKL's vector math library is needed for position_trig='mkl': {where}")
    a = np.ascontiguousarray(x, dtype=np.float32)
    if a.size >= 2**31:
        raise ValueError(f"vml_sin_cos_f32: {a.size} entries is more than MKL_INT holds")
    s, c = np.empty_like(a), np.empty_like(a)
    mode = _VML_HA | _VML_ERRMODE_IGNORE
    lib.vmsSin(a.size, a.ctypes.data, s.ctypes.data, mode)
    lib.vmsCos(a.size, a.ctypes.data, c.ctypes.data, mode)
    return s, c
