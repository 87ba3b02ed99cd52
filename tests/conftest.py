"""Shared test helpers: where the official fixtures live, and float64 on demand."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def fixtures_root() -> Path:
    """``$EMATCH_FIXTURES`` if set, else ``../shared/fixtures`` beside the repository."""
    env = os.environ.get("EMATCH_FIXTURES")
    return Path(env) if env else REPO.parent / "shared" / "fixtures"


def official_fixture(name: str) -> Path:
    """Path of ``official/<name>``; skips (or fails under ``CI=true``) when it is absent."""
    path = fixtures_root() / "official" / name
    if not path.exists():
        msg = f"official fixture {path} not found (set EMATCH_FIXTURES to the fixtures folder)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def mvsec_fixture(name: str) -> Path:
    """Path of ``mvsec/<name>`` (the MVSEC-format fixture); skips (or fails under ``CI=true``) when it is absent."""
    path = fixtures_root() / "mvsec" / name
    if not path.exists():
        msg = f"MVSEC fixture {path} not found (set EMATCH_FIXTURES to the fixtures folder)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def parity_npz():
    import numpy as np

    return dict(np.load(official_fixture("parity.npz")))


@pytest.fixture(scope="session")
def official_weights_path() -> Path:
    return official_fixture("weights.pth")


def fresh_tiny_params(cfg, seed=0):
    """Parameters of a freshly initialised model: shapes from ``nnx.eval_shape`` (no initialiser runs),
    values drawn here (fan-in scaled normal weights, zero vectors)."""
    import math

    import jax
    import numpy as np
    from flax import nnx

    from ematch_jax.model import EMatch

    _, state = nnx.split(nnx.eval_shape(lambda: EMatch(cfg, rngs=nnx.Rngs(seed))))
    rng = np.random.default_rng(seed)

    def fill(x):
        if len(x.shape) < 2:
            return np.zeros(x.shape, x.dtype)
        return (rng.normal(size=x.shape) / math.sqrt(math.prod(x.shape[:-1]))).astype(x.dtype)

    return jax.tree_util.tree_map(fill, state)


@pytest.fixture(scope="module")
def tiny_model_dir(tmp_path_factory):
    """A model directory of a freshly initialised tiny model (one attention block)."""
    from ematch_jax.io.model_dir import save_model
    from ematch_jax.model import get_config

    cfg = get_config("tiny", num_blocks=1)
    return save_model(tmp_path_factory.mktemp("model") / "tiny", cfg, fresh_tiny_params(cfg))


@pytest.fixture(scope="module")
def cached_predictors():
    """``Predictor.from_checkpoint`` memoised per path for one test module, so each (task, shape) compiles once."""
    from ematch_jax.eval.predictor import Predictor

    real = Predictor.from_checkpoint.__func__
    cache = {}

    def from_checkpoint(cls, path, x64=False, *, ops=None):
        key = (str(path), bool(x64), ops)
        if key not in cache:
            cache[key] = real(cls, path, x64=x64, ops=ops)
        return cache[key]

    mp = pytest.MonkeyPatch()
    mp.setattr(Predictor, "from_checkpoint", classmethod(from_checkpoint))
    yield cache
    mp.undo()


def need_native_kernels(options=None):
    """Skip unless ``ematch_jax.kernels.cpu_ops(options)`` runs here (the native CPU kernels build and load);
    under ``CI=true`` on an x86-64 machine with AVX-512F or AVX2 + FMA (CI's, with g++), fail instead: there
    they must build. Returns the instruction set ``options.isa`` resolves to here."""
    from ematch_jax.kernels import CpuOptions, cpu_ops_unavailable_reason, native

    options = CpuOptions() if options is None else options
    reason = cpu_ops_unavailable_reason(options)
    if reason is None:
        return native.instruction_set(options.isa)
    reason = f"native CPU kernels unavailable: {reason}"
    if os.environ.get("CI", "").lower() == "true" and native.instruction_set(options.isa) is not None:
        pytest.fail(reason)
    pytest.skip(reason)


def need_package(module: str, label: str):
    """The imported ``module`` (a package of the test extra), or skip saying how to install it; under
    ``CI=true`` fail instead."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as e:
        reason = f"needs {label} (pip install -e '.[test]'): {e}"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(reason)
        pytest.skip(reason)


def need_cv2():
    """``cv2`` (OpenCV), as :func:`need_package`."""
    return need_package("cv2", "OpenCV")
