"""The Broyden depth estimate converges on a scripted motion and never leaves its bounds."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from covg_jax.model import camera, depth, kinematics as kin
from covg_jax.config import DepthConfig, resolve_config
from covg_jax.model.scene import scene_from_config

CFG = resolve_config("paper_sim")
K = camera.Intrinsics.from_config(CFG.camera, jnp.float64)
GEOM = kin.Geometry.from_config(CFG.robot, jnp.float64)
LIM = kin.Limits.from_config(CFG.robot, jnp.float64)


def _run(u_of_t, steps=400, dt=0.02, dcfg=DepthConfig(z_init=4.0, z_min=0.2, z_max=20.0, gain=0.5)):
    scene = scene_from_config(CFG, jnp.float64)
    P = scene.target_points
    # start 3 m from the target, looking at it
    state0 = jnp.array([8.5, 5.0, jnp.pi, 0.0, 0.0])
    from covg_jax.model.scene import point_gimbal

    state0 = point_gimbal(CFG, state0, P)

    def body(carry, k):
        state, est = carry
        u = u_of_t(k * dt)
        proj0 = camera.project(K, kin.points_in_camera(state, GEOM, P))
        state1 = kin.integrate(state, u, dt, LIM)
        # the twist over the sample: trapezoid of the camera Jacobian at both ends
        twist = 0.5 * (kin.camera_jacobian(state, GEOM) + kin.camera_jacobian(state1, GEOM)) @ u
        proj1 = camera.project(K, kin.points_in_camera(state1, GEOM, P))
        est = depth.update_depth(est, dcfg, K, proj0.s, proj1.s, twist, dt, proj0.visible & proj1.visible)
        return (state1, est), (est.Z, proj1.Z)

    (_, est), (Zs, Ztrue) = jax.lax.scan(body, (state0, depth.init_depth(dcfg, dtype=jnp.float64)), jnp.arange(steps))
    return Zs, Ztrue


def test_converges_to_true_depths_in_scripted_motion():
    # back away and weave while the gimbal sways: translational flow excites every point
    u_of_t = lambda t: jnp.array([-0.15, 0.2 * jnp.sin(t), 0.3 * jnp.cos(2 * t), 0.1 * jnp.sin(3 * t)])
    Zs, Ztrue = _run(u_of_t)
    rel = jnp.abs(Zs[-1] - Ztrue[-1]) / Ztrue[-1]
    assert float(rel.max()) < 0.01, (Zs[-1], Ztrue[-1])
    # starts wrong (z_init = 4 m vs ~2-4 m) and gets right within the first half
    rel_half = jnp.abs(Zs[200] - Ztrue[200]) / Ztrue[200]
    assert float(rel_half.max()) < 0.03


def test_pure_camera_rotation_holds_the_estimate():
    # a camera twist with no translation carries no depth information: the estimate is held
    dcfg = DepthConfig(z_init=4.0)
    est = depth.init_depth(dcfg, dtype=jnp.float64)
    s = jnp.array([300.0, 200, 340, 200, 340, 240, 300, 240])
    out = depth.update_depth(est, dcfg, K, s, s + 3.0, jnp.array([0.0, 0, 0, 0.1, -0.2, 0.3]), 0.05)
    np.testing.assert_allclose(out.Z, 4.0)
    assert not bool(out.updated.any())


@settings(max_examples=40, deadline=None)
@given(
    st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=8, max_size=8),
    st.lists(st.floats(-1e4, 1e4, allow_nan=False), min_size=8, max_size=8),
    st.lists(st.floats(-50, 50, allow_nan=False), min_size=6, max_size=6),
    st.floats(0.1, 20.0),
)
def test_estimate_never_leaves_bounds(s0, s1, tw, z0):
    dcfg = DepthConfig(z_init=2.0, z_min=0.2, z_max=20.0, gain=1.0)
    est = depth.DepthEstimate(Z=jnp.full(4, z0), updated=jnp.zeros(4, bool))
    est = depth.update_depth(est, dcfg, K, jnp.array(s0), jnp.array(s1), jnp.array(tw), 0.05)
    assert bool(jnp.all(est.Z >= 0.2 - 1e-12) & jnp.all(est.Z <= 20.0 + 1e-9))


def test_nan_pixels_are_not_propagated():
    dcfg = DepthConfig()
    est = depth.init_depth(dcfg, dtype=jnp.float64)
    s = jnp.array([300.0, 200, 340, 200, 340, 240, 300, jnp.nan])
    out = depth.update_depth(est, dcfg, K, s, s + 1.0, jnp.array([0.1, 0, 0.2, 0, 0, 0]), 0.05)
    assert bool(jnp.all(jnp.isfinite(out.Z)))
    assert not bool(out.updated[3])
    assert float(out.Z[3]) == dcfg.z_init
