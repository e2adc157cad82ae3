"""Shared test setup: float64 everywhere (tests check identities to 1e-9)."""
import os

# one OpenBLAS thread before NumPy loads (covg_jax/__init__.py says why: jax-ml/jax#38056)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

# The suite is compile-bound (docs/compile_cache.md "Where the suite's time goes"): XLA's CPU
# backend without its new fusion emitters and with LLVM at -O0 compiles the closed-loop programs
# ~3-4x faster and runs them slower, IEEE semantics unchanged (no fast-math). Fresh clone, 2 cores,
# 2026-12-24: the suite 1092 s -> 460 s. Only the tests: the library and `covg` keep XLA's
# defaults, and tests/test_xla_flags.py checks that a closed loop compiled with XLA's defaults
# equals the suite's to float64 round-off. XLA_FLAGS set by the caller wins; subprocesses the
# tests start inherit it. A run that selects the slow tests (`pytest -m slow`: long sweeps and
# training, run-time bound, ~4x slower at -O0) keeps XLA's defaults (pytest_configure below; the
# backend starts lazily, after it).
TEST_XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0"
_CALLER_XLA_FLAGS = "XLA_FLAGS" in os.environ

os.environ.setdefault("XLA_FLAGS", TEST_XLA_FLAGS)


def compiled_at_xla_defaults(fn, *args):
    """``jax.jit(fn)`` compiled for ``args`` at XLA's default backend optimization level (as the
    library runs), where the suite's -O0 misbehaves (docs/compile_cache.md: a NaN gradient, a
    1-ulp difference between two programs)."""
    import jax

    return jax.jit(fn).lower(*args).compile(compiler_options={"xla_backend_optimization_level": 2})


def selects_slow_tests(markexpr: str) -> bool:
    """Whether a ``-m`` expression runs the slow tests (``slow``, ``slow or ...``; not the
    default ``not slow``)."""
    return "slow" in markexpr.replace("not slow", "")


def pytest_configure(config):
    if not _CALLER_XLA_FLAGS and selects_slow_tests(config.getoption("markexpr", "") or ""):
        os.environ.pop("XLA_FLAGS", None)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

# One persistent compilation cache for the whole suite (covg_jax/cache.py, docs/compile_cache.md):
# each test module drops its jit caches (below), and the next module that builds the same closed
# loop, or the other worker, reads the executable instead of compiling it again; a second run of
# the suite compiles almost nothing. COVG_TEST_CACHE_DIR moves it; COVG_TEST_CACHE_DIR=off skips it.
# Subprocesses and `covg` commands run by the tests inherit it through COVG_CACHE_DIR.
from covg_jax import cache as _cache  # noqa: E402

_test_cache = os.environ.get("COVG_TEST_CACHE_DIR",
                             os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".pytest_cache", "covg-xla"))
os.environ[_cache.ENV_DIR] = _test_cache
_cache.enable()

# Hypothesis profiles for the fuzz tests (tests/test_fuzz_*.py, docs/robustness_fuzz.md): "ci" is the
# default (a few examples per test, the whole fuzz set in well under a minute); "long" is what
# experiments/fuzz_long.py runs (FUZZ_EXAMPLES examples per test). Pick one with
# --hypothesis-profile=long or HYPOTHESIS_PROFILE=long. No example database: the working tree is shared.
try:
    from hypothesis import HealthCheck, settings

    _fuzz = dict(deadline=None, database=None, print_blob=True,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large, HealthCheck.filter_too_much])
    settings.register_profile("ci", max_examples=int(os.environ.get("FUZZ_CI_EXAMPLES", "25")), **_fuzz)
    settings.register_profile("long", max_examples=int(os.environ.get("FUZZ_EXAMPLES", "1000")), **_fuzz)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:  # hypothesis is a test extra; tests that need it import it themselves
    pass


try:
    import pytest

    @pytest.fixture(autouse=True, scope="module")
    def _free_compiled_programs():
        """Drop jit caches after each test module: the whole suite in one process otherwise keeps
        every compiled program alive (hundreds of MPC/QP executables), and a full run crashed once
        inside an XLA compile late in the suite."""
        yield
        jax.clear_caches()
except ImportError:
    pass


# The longest test files first (pytest-xdist `--dist loadfile` hands files to the two workers in
# collection order, one at a time as a worker frees up): with the longest last, one worker ran
# its last file for minutes while the other sat idle. Longest-first is the classic list
# scheduling that bounds that tail. Sums of per-test durations of a fresh-clone run (2026-12-23,
# `pytest --durations=60`), longest first; files not listed keep their order after these.
HEAVY_FILES = ("test_sweep.py", "test_goal_guidance.py", "test_distributed.py", "test_mpc.py", "test_train.py",
               "test_qp_structured.py", "test_nmpc_solver.py", "test_bag.py", "test_segments.py", "test_export.py",
               "test_qp_solver.py", "test_faults.py", "test_reproduce.py", "test_system.py", "test_cli.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(HEAVY_FILES)}
    items.sort(key=lambda item: rank.get(os.path.basename(str(item.fspath)), len(HEAVY_FILES)))  # stable: order within a file kept


# Where the suite's time goes: COVG_TEST_COMPILE_LOG=path appends one JSON line per test (its
# node id, wall seconds, and the seconds and count of XLA backend compiles, jaxpr tracing and
# lowering it triggered; each xdist worker appends its own lines). Read it with
# experiments/test_compile_report.py (per file, the slowest tests, the totals).
_compile_log = os.environ.get("COVG_TEST_COMPILE_LOG")
if _compile_log:
    import json as _json
    import time as _time

    from jax import monitoring as _monitoring

    _acc = {}

    def _on_duration(event, duration, **_kw):
        if event.startswith("/jax/core/compile/"):
            name = event.rsplit("/", 1)[-1]
            _acc[name] = _acc.get(name, 0.0) + duration
            _acc[name + "_n"] = _acc.get(name + "_n", 0) + 1
            if name == "backend_compile_duration" and duration < _cache.min_compile_s():  # eager ops, tiny jits: not cached on disk
                _acc["small_compile_s"] = _acc.get("small_compile_s", 0.0) + duration
                _acc["small_compile_n"] = _acc.get("small_compile_n", 0) + 1

    _monitoring.register_event_duration_secs_listener(_on_duration)

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_protocol(item, nextitem):
        _acc.clear()
        t0 = _time.perf_counter()
        yield
        row = {"test": item.nodeid, "wall_s": round(_time.perf_counter() - t0, 3),
               **{k: (round(v, 3) if isinstance(v, float) else v) for k, v in _acc.items()}}
        with open(_compile_log, "a") as f:
            f.write(_json.dumps(row) + "\n")
