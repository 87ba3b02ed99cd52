"""ematch_jax.kernels.host_memory: freed blocks stay in the process (no page faults on reuse), and the opt-out."""
from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

# Allocates and frees a 256 MB block twice, touching every page; prints the minor page faults of the
# second round. With glibc's defaults the block is mmap'd anew (65k faults), kept it is reused.
_PROBE = r"""
import ctypes, resource
from ematch_jax.kernels.host_memory import keep_freed_memory
kept = keep_freed_memory()
assert keep_freed_memory() == kept  # idempotent
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
def round_():  # as XLA:CPU does with a program's temporaries (numpy would ask for huge pages)
    p = libc.malloc(256 * 2**20); ctypes.memset(p, 1, 256 * 2**20); libc.free(p)
round_()
r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
round_()
print(kept, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
"""

glibc_only = pytest.mark.skipif(platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
                                reason="the settings are glibc's; elsewhere keep_freed_memory does nothing")


def _probe(env_value: str | None) -> tuple[bool, int]:
    env = dict(os.environ)
    env.pop("EMATCH_JAX_HOST_MALLOC", None)
    if env_value is not None:
        env["EMATCH_JAX_HOST_MALLOC"] = env_value
    out = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, check=True)
    kept, faults = out.stdout.split()
    return kept == "True", int(faults)


@glibc_only
def test_freed_memory_is_reused_without_page_faults():
    kept, faults = _probe(None)
    assert kept
    assert faults < 1000, faults          # 65,536 pages if the block were mapped in again


@pytest.mark.quick
@glibc_only
def test_opt_out_leaves_glibc_defaults():
    kept, faults = _probe("system")
    assert not kept
    assert faults > 30_000, faults        # mmap'd anew: every touched page faults
