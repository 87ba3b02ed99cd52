"""Everything that makes the network fast on a CPU, behind one constructor: ``cpu_ops(CpuOptions()) -> Ops``.

``EMatch(cfg, ops=cpu_ops())`` runs the native kernels (``native/``: AVX-512F or AVX2 + FMA, built on first
use with the machine's C++ compiler, called through ``jax.ffi``), Winograd convolutions, chunked attention
and the release's MKL position tables; ``EMatch(cfg)`` (``Ops()``) runs plain XLA anywhere. The same
parameters give the same outputs with either, to float rounding. :func:`resolve_ops` turns the commands'
``--ops xla|cpu|auto`` into an ``Ops``. Nothing here is switched by a module flag or an environment variable.
"""
from __future__ import annotations

import dataclasses
import warnings

from ematch_jax.kernels.options import CpuOptions
from ematch_jax.model.ops import Ops

__all__ = ["CpuOptions", "OPS_CHOICES", "cpu_ops", "cpu_ops_unavailable_reason", "resolve_ops"]

OPS_CHOICES = ("auto", "cpu", "xla")


def cpu_ops_unavailable_reason(options: CpuOptions = CpuOptions()) -> str | None:
    """Why :func:`cpu_ops` cannot run here with ``options`` (None where it can): no x86-64 CPU with AVX-512F or
    AVX2 + FMA, no C++ compiler, a failed build. Builds the kernels on first use."""
    from ematch_jax.kernels import native

    return native.unavailable_reason(options.isa)


def cpu_ops(options: CpuOptions = CpuOptions()) -> Ops:
    """The CPU forms of every operation, with ``options`` (``isa='auto'`` resolved to the set this CPU runs).

    Raises ``RuntimeError`` (saying why) where the native kernels cannot run here; use
    ``resolve_ops('auto')`` to fall back to ``Ops()`` instead.
    """
    from ematch_jax.kernels import mkl, native
    from ematch_jax.kernels.attention import CpuAttention, CpuWindowAttention
    from ematch_jax.kernels.conv import CpuConv, CpuDotGeneral, fused_conv_shared_input
    from ematch_jax.kernels.correlation import CpuCorrelation
    from ematch_jax.model.ops import separate_convs
    from ematch_jax.model.position import numpy_sin_cos

    reason = cpu_ops_unavailable_reason(options)
    if reason is not None:
        raise RuntimeError(f"cpu_ops: the native CPU kernels cannot run here: {reason} (use Ops() or --ops xla)")
    options = dataclasses.replace(options, isa=native.instruction_set(options.isa))
    sin_cos = mkl.vml_sin_cos_f32 if options.release_position_tables and mkl.mkl_available() else numpy_sin_cos
    return Ops(conv=CpuConv(options), dot_general=CpuDotGeneral(options),
               conv_shared_input=fused_conv_shared_input if options.fused_gru_gates else separate_convs,
               attention=CpuAttention(options), window_attention=CpuWindowAttention(options),
               correlation=CpuCorrelation(options), sin_cos=sin_cos, name="cpu")


def resolve_ops(choice: str = "auto", options: CpuOptions = CpuOptions()) -> Ops:
    """``'xla'``: ``Ops()``; ``'cpu'``: :func:`cpu_ops` (an error where it cannot run); ``'auto'``: ``cpu_ops``
    where JAX's default backend is the CPU and the kernels run, else ``Ops()`` (with a warning saying why,
    on a CPU)."""
    if choice not in OPS_CHOICES:
        raise ValueError(f"ops must be one of {', '.join(OPS_CHOICES)}, got {choice!r}")
    if choice == "xla":
        return Ops()
    if choice == "cpu":
        return cpu_ops(options)
    import jax

    if jax.default_backend() != "cpu":
        return Ops()
    reason = cpu_ops_unavailable_reason(options)
    if reason is not None:
        warnings.warn(f"ematch_jax: --ops auto runs XLA's own programs on this CPU ({reason})", RuntimeWarning,
                      stacklevel=2)
        return Ops()
    return cpu_ops(options)
