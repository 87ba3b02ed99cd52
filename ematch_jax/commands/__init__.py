"""Subcommands of the ``ematch-jax`` console script, one module each.

Every module defines ``HELP`` (one line), ``add_arguments(parser)`` and ``run(args) -> int``.
Heavy imports (jax, h5py) belong inside ``run`` so that ``ematch-jax --help`` stays fast.
"""
