"""Autodiff is the reference for the analytic camera model (eq. 3-8)."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from covg_jax.model import camera, kinematics as kin

K = camera.Intrinsics(*(jnp.asarray(v, jnp.float64) for v in (320.0, 300.0, 320.0, 240.0, 640.0, 480.0)))
GEOM = kin.Geometry(
    pan_offset=jnp.array([0.12, -0.03, 0.45]),
    tilt_offset=jnp.array([0.02, 0.01, 0.06]),
    camera_offset=jnp.array([0.05, -0.02, 0.03]),
)

floats = st.floats(-1.0, 1.0, allow_nan=False)


def _state_and_target(draw_vals):
    x, y, th, psi, phi = draw_vals[:5]
    state = jnp.array([x * 3, y * 3, th * 3.1, psi * 2.5, phi * 1.0])
    return state


def _target_in_front(state, offsets):
    # points 1.5 - 4 m in front of the camera
    wMc = kin.camera_pose(state, GEOM)
    cP = jnp.array([[-0.3, 0.3, -0.3, 0.3], [-0.2, -0.2, 0.25, 0.25], [2.0, 2.2, 1.8, 2.5]]) + 0.2 * offsets.reshape(3, 4)
    return wMc[:3, :3] @ cP + wMc[:3, 3:4]


@settings(max_examples=60, deadline=None)
@given(st.lists(floats, min_size=5, max_size=5), st.lists(floats, min_size=4, max_size=4), st.lists(floats, min_size=12, max_size=12))
def test_feature_jacobian_matches_jvp_of_projection(sv, uv, off):
    state = _state_and_target(sv)
    u = jnp.array(uv) * jnp.array([0.8, 1.0, 1.5, 1.5])
    wP = _target_in_front(state, jnp.array(off))

    def pixels(t):
        # state moving along u: base unicycle rates + gimbal rates (eq. 8)
        xdot = jnp.array([u[0] * jnp.cos(state[2]), u[0] * jnp.sin(state[2]), u[1], u[2], u[3]])
        return camera.project(K, kin.points_in_camera(state + t * xdot, GEOM, wP)).s

    s, sdot_ad = jax.jvp(pixels, (0.0,), (1.0,))
    Z = kin.points_in_camera(state, GEOM, wP)[2]
    A = kin.feature_jacobian(K, state, GEOM, s, Z)
    sdot = A @ u
    np.testing.assert_allclose(sdot, sdot_ad, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(sdot_ad)) + 1.0))


@settings(max_examples=60, deadline=None)
@given(st.lists(floats, min_size=5, max_size=5), st.lists(floats, min_size=4, max_size=4))
def test_camera_jacobian_matches_autodiff_twist(sv, uv):
    state = _state_and_target(sv)
    u = jnp.array(uv)
    xdot = jnp.array([u[0] * jnp.cos(state[2]), u[0] * jnp.sin(state[2]), u[1], u[2], u[3]])
    wMc, dwMc = jax.jvp(lambda t: kin.camera_pose(state + t * xdot, GEOM), (0.0,), (1.0,))
    R = wMc[:3, :3]
    v_c = R.T @ dwMc[:3, 3]  # linear velocity of the optical centre, in c
    W = R.T @ dwMc[:3, :3]  # skew(omega_c)
    w_c = jnp.array([W[2, 1], W[0, 2], W[1, 0]])
    np.testing.assert_allclose(W, -W.T, atol=1e-12)
    np.testing.assert_allclose(kin.camera_jacobian(state, GEOM) @ u, jnp.concatenate([v_c, w_c]), rtol=1e-9, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(st.lists(floats, min_size=5, max_size=5), st.lists(floats, min_size=3, max_size=3), st.lists(floats, min_size=12, max_size=12))
def test_moving_target_term_matches_jvp(sv, vv, off):
    state = _state_and_target(sv)
    wV = jnp.array(vv)
    wP = _target_in_front(state, jnp.array(off))
    s, sdot_ad = jax.jvp(lambda t: camera.project(K, kin.points_in_camera(state, GEOM, wP + t * wV[:, None])).s, (0.0,), (1.0,))
    Z = kin.points_in_camera(state, GEOM, wP)[2]
    np.testing.assert_allclose(kin.target_feature_rate(K, state, GEOM, s, Z, wV), sdot_ad, rtol=1e-9, atol=1e-9)


def test_tilt_sign_positive_looks_down():
    state = jnp.array([0.0, 0.0, 0.0, 0.0, 0.3])
    wMc = kin.camera_pose(state, GEOM)
    optical_axis = wMc[:3, 2]
    assert optical_axis[2] < 0  # looking down
    assert optical_axis[0] > 0


def test_zero_gimbal_looks_along_base_x():
    state = jnp.array([1.0, 2.0, 0.7, 0.0, 0.0])
    ax = kin.camera_pose(state, GEOM)[:3, 2]
    np.testing.assert_allclose(ax, [np.cos(0.7), np.sin(0.7), 0.0], atol=1e-12)


def test_integrate_exact_arc_and_limits():
    lim = kin.Limits(
        u_min=jnp.array([-0.2, -1.0, -1.5, -1.5]), u_max=jnp.array([0.8, 1.0, 1.5, 1.5]),
        du_max=jnp.array([1.0, 2.0, 5.0, 5.0]), angle_min=jnp.array([-1.0, -0.5]), angle_max=jnp.array([1.0, 0.5]),
    )
    x0 = jnp.array([0.0, 0.0, 0.0, 0.9, 0.0])
    u = jnp.array([0.5, 0.5, 1.0, 0.0])
    # 100 small steps vs one exact arc of the same duration
    fine = jax.lax.fori_loop(0, 1000, lambda i, x: kin.integrate(x, u, 0.001, lim), x0)
    one = kin.integrate(x0, u, 1.0, lim)
    np.testing.assert_allclose(one[:3], fine[:3], atol=1e-9)
    assert one[3] == 1.0  # pan clipped to its box
    # saturation: rate limit then box
    us = kin.saturate_input(jnp.array([5.0, -5.0, 0.0, 0.0]), jnp.zeros(4), lim, 0.1)
    np.testing.assert_allclose(us, [0.1, -0.2, 0.0, 0.0])


def test_pointing_angles_center_the_target():
    base = jnp.array([0.5, -0.2, 0.4])
    target = jnp.array([4.0, 2.0, 1.5])
    ang = kin.pointing_angles(base, target, GEOM)
    cp = kin.points_in_camera(jnp.concatenate([base, ang]), GEOM, target[:, None])[:, 0]
    assert cp[2] > 0
    np.testing.assert_allclose(cp[:2] / cp[2], 0.0, atol=1e-9)
    assert ang[1] < 0  # target above: looks up (negative tilt)
