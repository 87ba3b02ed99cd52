"""Shared test helpers (where the official fixtures live, float64 on demand) and the suite's machinery: one
XLA compilation cache for the whole session, its subprocesses included, and the tiers (``quick``, ``slow``)
with a check that every test over :data:`SLOW_S` seconds is marked ``slow``."""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: a test whose setup, call and teardown together take longer than this must be marked ``slow``
SLOW_S = 20.0
#: XLA's CPU compiler with LLVM's optimisation off: compiling is most of the suite's time and these flags halve
#: it, while the programs (HLO, fusion, the native kernels) are the same, so results differ by float rounding
#: at most. ``EMATCH_TEST_XLA_DEFAULTS=1`` runs the suite with XLA's defaults instead.
FAST_COMPILE_FLAGS = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _fast_compile() -> bool:
    return os.environ.get("EMATCH_TEST_XLA_DEFAULTS", "") in ("", "0")


def suite_xla_flags(extra: str = "") -> str:
    """``XLA_FLAGS`` for a subprocess a test starts: the suite's compile flags and ``extra`` (e.g. a device
    count), nothing inherited from the caller's own ``XLA_FLAGS``."""
    return " ".join(f for f in (FAST_COMPILE_FLAGS if _fast_compile() else "", extra) if f)


# ------------------------------------------------------------------------------------------------------------
# one compilation cache for the session
# ------------------------------------------------------------------------------------------------------------
def pytest_configure(config):
    """The suite's compile flags (:data:`FAST_COMPILE_FLAGS`), and JAX's persistent compilation cache in one
    folder for the whole session, both through the environment,
    so in-process tests, xdist workers and the subprocesses tests start (which inherit it) compile each
    program once. A ``JAX_COMPILATION_CACHE_DIR`` already set is used as it is (e.g. kept across runs: JAX keys
    its entries by program, flags and versions, so a stale entry is never loaded)."""
    if hasattr(config, "workerinput"):  # an xdist worker: the controller has set the environment
        return
    flags = os.environ.get("XLA_FLAGS", "")
    if _fast_compile() and FAST_COMPILE_FLAGS not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_COMPILE_FLAGS}".strip()
    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        path = tempfile.mkdtemp(prefix="ematch-tests-xla-")
        config._ematch_compile_cache = path
        os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
    if "jax" in sys.modules:  # imported by a plugin before this hook: its options were read already
        import jax

        jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        jax.config.update("jax_persistent_cache_min_compile_time_secs",
                          float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
        jax.config.update("jax_persistent_cache_min_entry_size_bytes",
                          int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]))


def pytest_unconfigure(config):
    path = getattr(config, "_ematch_compile_cache", None)
    if path:
        shutil.rmtree(path, ignore_errors=True)


# ------------------------------------------------------------------------------------------------------------
# tiers: every test over SLOW_S seconds is marked slow, checked on the run's own durations
# ------------------------------------------------------------------------------------------------------------
#: test modules whose module-scoped fixtures are expensive (a training run; the plain gradients every remat policy
#: is compared with): their tests stay on one xdist worker, so the fixture is computed once
ONE_WORKER_MODULES = ("tests/test_multihost.py", "tests/test_remat.py")


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(session, config, items):
    """The ``slow`` tests first (in their collection order, then the rest), so that with ``-n 2`` the long ones
    run side by side from the start instead of one alone at the end; the tests of :data:`ONE_WORKER_MODULES`
    in one xdist group."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: collection order within each
    for item in items:
        module = item.nodeid.split("::")[0]
        if module in ONE_WORKER_MODULES:
            item.add_marker(pytest.mark.xdist_group(module))


_SECONDS: dict[str, list] = {}  # nodeid -> [setup + call + teardown seconds, marked slow]
_QUICK_MODULES: dict[str, bool] = {}  # test module -> has a quick test


def pytest_runtest_logreport(report):
    """Every test's phases, as the controller sees them (with xdist too)."""
    entry = _SECONDS.setdefault(report.nodeid, [0.0, "slow" in report.keywords])
    entry[0] += report.duration
    module = report.nodeid.split("::")[0]
    _QUICK_MODULES[module] = _QUICK_MODULES.get(module, False) or "quick" in report.keywords


def modules_without_quick_tests(config) -> list[str]:
    """On a run of the whole suite (no paths, no ``-k`` or ``-m``), the test modules none of whose tests is marked
    ``quick``: the quick tier must touch every module."""
    if (config.args_source != pytest.Config.ArgsSource.TESTPATHS or config.option.keyword
            or config.option.markexpr):
        return []
    return sorted(m for m, quick in _QUICK_MODULES.items() if not quick)


def unmarked_slow_tests(seconds: dict | None = None, limit: float = SLOW_S) -> list[tuple[str, float]]:
    """``(nodeid, seconds)`` of the tests that took longer than ``limit`` without the ``slow`` marker."""
    seconds = _SECONDS if seconds is None else seconds
    return sorted(((k, s) for k, (s, slow) in seconds.items() if s > limit and not slow), key=lambda r: -r[1])


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session, exitstatus):
    """Fail the run when a test took over :data:`SLOW_S` seconds and is not marked ``slow`` (so ``-m quick`` and
    ``-m 'not slow'`` keep selecting what they promise), or when a module has no quick test; both are listed in
    the summary."""
    if hasattr(session.config, "workerinput"):
        return
    offenders = unmarked_slow_tests()
    session.config._ematch_unmarked_slow = offenders
    lacking = modules_without_quick_tests(session.config)
    session.config._ematch_modules_without_quick = lacking
    if (offenders or lacking) and session.exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    offenders = getattr(config, "_ematch_unmarked_slow", [])
    if offenders:
        terminalreporter.section(f"tests over {SLOW_S:.0f} s not marked slow (mark them @pytest.mark.slow)", red=True)
        for nodeid, sec in offenders:
            terminalreporter.write_line(f"{sec:7.1f} s  {nodeid}")
    lacking = getattr(config, "_ematch_modules_without_quick", [])
    if lacking:
        terminalreporter.section("test modules without a quick test (mark a cheap one @pytest.mark.quick)", red=True)
        for module in lacking:
            terminalreporter.write_line(module)


def fixtures_root() -> Path:
    """``$EMATCH_FIXTURES`` if set, else ``../shared/fixtures`` beside the repository."""
    env = os.environ.get("EMATCH_FIXTURES")
    return Path(env) if env else REPO.parent / "shared" / "fixtures"


def _fixture(folder: str, name: str, label: str) -> Path:
    """Path of ``<fixtures>/<folder>/<name>``; skips (or fails under ``CI=true``) when it is absent."""
    path = fixtures_root() / folder / name
    if not path.exists():
        msg = f"{label} {path} not found (set EMATCH_FIXTURES to the fixtures folder)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


def official_fixture(name: str) -> Path:
    """Path of ``official/<name>`` (the release's checkpoint and outputs), as :func:`_fixture`."""
    return _fixture("official", name, "official fixture")


def mvsec_fixture(name: str) -> Path:
    """Path of ``mvsec/<name>`` (the MVSEC-format fixture), as :func:`_fixture`."""
    return _fixture("mvsec", name, "MVSEC fixture")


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
