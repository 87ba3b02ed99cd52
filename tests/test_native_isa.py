"""The native kernels' instruction sets (ematch_jax/native/simd.h): which one a CPU gets, the override,
the errors, and each build's kernels against XLA in a fresh process."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from ematch_jax import native

AVX512 = frozenset({"avx512f", "avx2", "fma", "sse4_2"})
AVX2 = frozenset({"avx2", "fma", "sse4_2"})


@pytest.mark.parametrize("flags,asked,expected", [
    (AVX512, "", "avx512f"),            # the best set the CPU has
    (AVX2, "", "avx2"),                 # an AMD Zen 3 or an older Intel
    (frozenset({"avx2"}), "", None),    # AVX2 without FMA: neither build runs
    (frozenset(), "", None),            # not x86-64, or no /proc/cpuinfo
    (AVX512, "avx2", "avx2"),           # the override, e.g. to test the AVX2 build on AVX-512
    (AVX512, " AVX2 ", "avx2"),         # names are case- and space-insensitive
    (AVX2, "avx512f", None),            # an override the CPU lacks runs nothing
])
def test_instruction_set_choice(monkeypatch, flags, asked, expected):
    monkeypatch.setattr(native, "_cpu_flags", lambda: flags)
    monkeypatch.setenv("EMATCH_JAX_NATIVE_ISA", asked)
    assert native.instruction_set() == expected


def test_unknown_override_is_an_error_that_names_it(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_cpu_flags", lambda: AVX512)
    monkeypatch.setenv("EMATCH_JAX_NATIVE_ISA", "sse2")
    with pytest.raises(ValueError, match="EMATCH_JAX_NATIVE_ISA='sse2'.*avx512f, avx2"):
        native.instruction_set()
    # available() turns it into the reason, with a warning (the user asked for something)
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setenv("EMATCH_JAX_CACHE", str(tmp_path))
    with pytest.warns(RuntimeWarning, match="sse2"):
        assert not native.available()
    assert "EMATCH_JAX_NATIVE_ISA='sse2'" in native.unavailable_reason()


def test_cpu_without_either_set_is_reported_quietly(monkeypatch, recwarn):
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setattr(native, "_cpu_flags", lambda: frozenset({"sse2"}))
    monkeypatch.delenv("EMATCH_JAX_NATIVE_ISA", raising=False)
    assert not native.available()
    assert "neither AVX-512F nor AVX2" in native.unavailable_reason()
    assert native.loaded_instruction_set() is None
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]  # XLA's programs: nothing wrong


def test_each_set_has_its_own_library():
    a, b = native.library_path("avx512f"), native.library_path("avx2")
    assert a != b and "avx512f" in a.name and "avx2" in b.name
    assert "-mavx512f" in native.build_flags("avx512f") and "-mavx2" in native.build_flags("avx2")
    assert "-mfma" in native.build_flags("avx2")


# The kernels of one build against XLA's programs, in a fresh process (the library is loaded once per
# process): attention forward and gradients (global and shifted windows), the dense kernel both ways,
# the local correlation and its gradients, a convolution's weight gradient, a Winograd convolution and
# matmul_tn (two parts of K, row and column tails).
_CHECK = r"""
import numpy as np, jax, jax.numpy as jnp, sys
from ematch_jax import native
from ematch_jax.model import attention as A, layers
from ematch_jax.model.conv_weight_grad_cpu import conv_weight_grad
from ematch_jax.correlation import local_correlation_lookup
assert native.available(), native.unavailable_reason()
assert native.loaded_instruction_set() == sys.argv[1], native.loaded_instruction_set()
rng = np.random.default_rng(0)
f = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
def close(a, b, tol):
    err = float(jnp.max(jnp.abs(a - b)))
    assert err <= tol, err
q, k, v = f(2, 70, 20), f(2, 90, 20), f(2, 90, 20)
loss = lambda fn: (lambda q, k, v: jnp.sum(jnp.sin(fn(q, k, v))))
ours = lambda q, k, v: A.full_attention(q, k, v)
xla = lambda q, k, v: A.full_attention(q, k, v, chunk_rows=None)
close(ours(q, k, v), xla(q, k, v), 1e-5)
for a, b in zip(jax.grad(loss(ours), (0, 1, 2))(q, k, v), jax.grad(loss(xla), (0, 1, 2))(q, k, v)):
    close(a, b, 1e-4)
qw, kw, vw = f(1, 16, 24, 13), f(1, 16, 24, 13), f(1, 16, 24, 13)
win = lambda use: (lambda q, k, v: A.window_attention(q, k, v, splits=2, shift=True, use_native=use))
close(win(True)(qw, kw, vw), win(False)(qw, kw, vw), 1e-5)
for a, b in zip(jax.grad(loss(win(True)), (0, 1, 2))(qw, kw, vw), jax.grad(loss(win(False)), (0, 1, 2))(qw, kw, vw)):
    close(a, b, 1e-4)
x, w = f(53, 37), f(37, 29)
close(layers.dense_native(x, w), x @ w, 1e-4)
close(layers.dense_native(x, w.T, transpose=True), x @ w, 1e-4)
f0, f1 = f(1, 9, 11, 21), f(1, 9, 11, 21)
coords = jnp.asarray(rng.uniform(-2, 12, size=(1, 9, 11, 2)), jnp.float32)
lk = lambda m: (lambda a, b: local_correlation_lookup(a, b, coords, 2, method=m))
close(lk("native")(f0, f1), lk("taps")(f0, f1), 1e-5)
g_ours = jax.grad(lambda a, b: jnp.sum(jnp.sin(lk("native")(a, b))), (0, 1))(f0, f1)
g_xla = jax.grad(lambda a, b: jnp.sum(jnp.sin(lk("taps")(a, b))), (0, 1))(f0, f1)
for a, b in zip(g_ours, g_xla):
    close(a, b, 1e-4)
xc, wc = f(2, 10, 12, 19), f(3, 3, 19, 37)
conv = lambda w: jax.lax.conv_general_dilated(xc, w, (2, 2), ((1, 1), (1, 1)),
                                              dimension_numbers=("NHWC", "HWIO", "NHWC"))
dy = f(*conv(wc).shape)
close(conv_weight_grad(xc, dy, (3, 3), (2, 2), ((1, 1), (1, 1))), jax.vjp(conv, wc)[1](dy)[0], 1e-3)
from ematch_jax import winograd
xw, ww = f(2, 6, 8, 19), f(3, 3, 19, 11)
same = lambda x, w: jax.lax.conv_general_dilated(x, w, (1, 1), ((1, 1), (1, 1)),
                                                 dimension_numbers=("NHWC", "HWIO", "NHWC"))
close(winograd.conv3x3(xw, ww), same(xw, ww), 1e-4)
from ematch_jax.model.conv_weight_grad_cpu import matmul_tn
at, bt = f(3, 2100, 13), f(3, 2100, 70)
close(matmul_tn(at, bt), jnp.einsum("ekm,ekn->emn", at, bt, precision="highest"), 2e-3)
print("ok", native.loaded_instruction_set())
"""


@pytest.mark.parametrize("isa", list(native.INSTRUCTION_SETS))
def test_each_build_runs_its_kernels_like_xla(isa):
    """With ``EMATCH_JAX_NATIVE_ISA=isa``, a fresh process builds (or reuses) that library and its kernels
    give XLA's values and gradients. The sets this CPU lacks cannot run: their sources must still compile
    for them (``-fsyntax-only``: every template instantiated, no code generated)."""
    import platform

    if platform.machine().lower() not in ("x86_64", "amd64"):
        pytest.skip(f"x86-64 instruction sets; this machine is {platform.machine()}")
    runs_here = set(native.INSTRUCTION_SETS[isa][0]) <= native._cpu_flags()
    if not runs_here:  # this CPU cannot load that build: its sources must still compile for it
        import jax.ffi

        cxx = native._compiler()
        if cxx is None:
            pytest.skip("no C++ compiler")
        cmd = [cxx, *native.build_flags(isa), "-fsyntax-only", "-I", jax.ffi.include_dir(), *map(str, native.SOURCES)]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-3000:]
        return
    env = dict(os.environ, EMATCH_JAX_NATIVE_ISA=isa, JAX_PLATFORMS="cpu")
    env.pop("EMATCH_JAX_NATIVE", None)
    done = subprocess.run([sys.executable, "-c", _CHECK, isa], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split()[-2:] == ["ok", isa]
