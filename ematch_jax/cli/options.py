"""Command-line options several commands share: ``--ops``, the choice of the model's operations."""
from __future__ import annotations

import argparse

OPS_HELP = ("the model's operations: 'cpu' the native CPU kernels (x86-64 AVX-512 or AVX2), 'xla' plain XLA "
            "(any device), 'auto' (default) 'cpu' where the kernels build and run, else 'xla'; recorded in the "
            "run's outputs")


def add_ops_argument(parser: argparse.ArgumentParser) -> None:
    """``--ops {auto,cpu,xla}`` (default auto)."""
    parser.add_argument("--ops", choices=("auto", "cpu", "xla"), default="auto", help=OPS_HELP)


def ops_from_args(args):
    """The ``Ops`` that ``args.ops`` names (``ematch_jax.kernels.resolve_ops``); a one-line error where
    ``--ops cpu`` cannot run here."""
    from ematch_jax.errors import UserFacingError
    from ematch_jax.kernels import resolve_ops

    try:
        return resolve_ops(getattr(args, "ops", "auto") or "auto")
    except RuntimeError as e:
        raise UserFacingError(str(e)) from None
