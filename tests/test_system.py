"""The robot model pytree (covg_jax/model/system.py): built once from the config, the same values
as the per-function builders, and a step given it equals a step that builds its own."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.config import resolve_config
from covg_jax.control import controller as ctl
from covg_jax.model import camera, kinematics as kin, lidar
from covg_jax.model.scene import scene_from_config
from covg_jax.model.system import System
from covg_jax.sim import episode

CFG = resolve_config("paper_sim")


def test_system_holds_what_the_config_builds():
    sy = System.from_config(CFG, jnp.float32)
    for a, b in ((sy.K, camera.Intrinsics.from_config(CFG.camera, jnp.float32)), (sy.geom, kin.Geometry.from_config(CFG.robot, jnp.float32)),
                 (sy.limits, kin.Limits.from_config(CFG.robot, jnp.float32))):
        for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    np.testing.assert_array_equal(np.asarray(sy.beam_angles), np.asarray(lidar.beam_angles(CFG.lidar, jnp.float32)))
    assert sy.dt == CFG.sim.dt
    # a pytree: jit and vmap see its arrays, dt stays static
    assert len(jax.tree_util.tree_leaves(sy)) == len(jax.tree_util.tree_leaves((sy.K, sy.geom, sy.limits))) + 1


# slow tier (the CI run's 20-minute rule, ~45 s: two controller steps in one program)
@pytest.mark.slow
def test_a_step_given_the_system_equals_one_that_builds_it():
    scene = scene_from_config(CFG, jnp.float32)
    params = ctl.init_params(CFG, jnp.float32)
    obs, _ = episode.sense(CFG, scene, scene.start_state, jnp.zeros((), jnp.float32), jax.random.PRNGKey(0))
    st = ctl.init_state(CFG, params, obs, jnp.float32)

    @jax.jit
    def both(p, c, o):
        sy = System.from_config(CFG, jnp.float32)
        return ctl.step(CFG, p, c, o, scene.s_star, scene.Z_star), ctl.step(CFG, p, c, o, scene.s_star, scene.Z_star, sy)

    (u0, _, i0), (u1, _, i1) = both(params, st, obs)
    np.testing.assert_array_equal(np.asarray(u0), np.asarray(u1))
    np.testing.assert_array_equal(np.asarray(i0.plan), np.asarray(i1.plan))
