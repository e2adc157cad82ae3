"""The suite compiles with faster-compiling XLA flags than users run (tests/conftest.py,
TEST_XLA_FLAGS): this checks that the closed loop a user's XLA defaults compile agrees with the one
the tests run, so a defect that shows only under XLA's defaults cannot hide behind the flags."""
import os
import subprocess
import sys

import numpy as np

_ROLLOUT = r"""
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
sys.path.insert(0, sys.argv[2])
from test_xla_flags import paper_scene_rollout

np.savez(sys.argv[1], **paper_scene_rollout())
"""


def paper_scene_rollout() -> dict:
    """The default controller's first 60 closed-loop steps on the paper scene, float64."""
    import jax
    import jax.numpy as jnp

    from covg_jax.config import resolve_config
    from covg_jax.control import controller as ctl, controllers
    from covg_jax.model.scene import scene_from_config
    from covg_jax.sim import episode as sim

    cfg = controllers.configure(resolve_config("paper_sim"), "covg_mpc")
    scene = scene_from_config(cfg, jnp.float64)
    params = ctl.init_params(cfg, jnp.float64)
    traj, _ = jax.jit(lambda p, s, k: sim.rollout(cfg, p, s, k, steps=60))(params, scene, jax.random.PRNGKey(3))
    return dict(states=np.asarray(traj.states), u=np.asarray(traj.u))


def test_closed_loop_under_xla_defaults_equals_the_suites_flags(tmp_path):
    """The same episode compiled here (the suite's flags) and, in a fresh process, with XLA's
    defaults (XLA_FLAGS empty)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    assert os.environ.get("XLA_FLAGS") is not None  # conftest set it (or the caller did)
    path = tmp_path / "xla_defaults.npz"
    env = dict(os.environ, XLA_FLAGS="", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", _ROLLOUT, str(path), os.path.dirname(os.path.abspath(__file__))], env=env,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    users = np.load(path)
    ours = paper_scene_rollout()
    assert ours["states"].shape == (61, 5)
    # the same episode: the base moved (not a trivially equal standstill) ...
    assert np.hypot(*(ours["states"][-1, :2] - ours["states"][0, :2])) > 0.1
    # ... and the two compilations agree to float64 round-off (measured 2e-15 m, 5e-15 in u)
    np.testing.assert_allclose(users["states"], ours["states"], rtol=0, atol=1e-10)
    np.testing.assert_allclose(users["u"], ours["u"], rtol=0, atol=1e-10)


def test_only_the_default_run_takes_the_suites_flags():
    from conftest import selects_slow_tests

    assert not selects_slow_tests("not slow")  # the default (pyproject addopts): the suite's flags
    assert not selects_slow_tests("")
    assert selects_slow_tests("slow")  # `pytest -m slow`: run-time bound, XLA's defaults
    assert selects_slow_tests("slow or not slow")
