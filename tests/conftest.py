"""Shared test setup: float64 everywhere (tests check identities to 1e-9)."""
import os

import jax

jax.config.update("jax_enable_x64", True)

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
