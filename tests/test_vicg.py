"""VICG (eq. 26-36): symmetry, steering direction, continuity."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings, strategies as st

from covg_jax.control import vicg
from covg_jax.config import VICGConfig

CFG = VICGConfig()
RF = 0.45
DB = np.deg2rad(1.0)


@functools.partial(jax.jit, static_argnums=(5,))
def _step(pts, m, theta, theta_t, dfilt, dt):
    # one compiled program per point count (hypothesis draws many): op by op, every primitive of
    # the step compiled once per shape cost ~1 s per shape
    return vicg.vicg_step(pts, m, theta, theta_t, dfilt, dt, RF, DB, CFG)


def run(points, mask=None, theta=0.0, theta_t=0.0, dfilt=0.0, dt=0.05):
    pts = jnp.asarray(points, jnp.float64).reshape(-1, 2)
    m = jnp.ones(pts.shape[0], bool) if mask is None else jnp.asarray(mask)
    f64 = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return _step(pts, m, f64(theta), f64(theta_t), f64(dfilt), dt)


def test_transition_functions():
    x = jnp.linspace(-1, 3, 401)
    f = vicg.smooth_step(x, 0.5, 1.0)
    assert float(f[x <= 0.5].max()) == 0.0 and float(f[x >= 1.5].min()) == 1.0
    assert bool(jnp.all(jnp.diff(f) >= 0))
    # C-infinity at the junction: derivatives vanish at the ends
    df = jax.vmap(jax.grad(lambda v: vicg.smooth_step(v, 0.5, 1.0)))(jnp.array([0.5, 1.5, 0.0]))
    np.testing.assert_allclose(df, 0.0, atol=1e-12)
    assert np.isfinite(np.asarray(jax.grad(vicg.g_smooth)(0.0)))


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0.1, 6.0), st.floats(-3.0, 3.0)), min_size=1, max_size=30))
def test_mirrored_obstacles_give_zero_force(pts):
    P = np.array(pts)
    mirrored = np.concatenate([P, P * np.array([1.0, -1.0])])
    out = run(mirrored)
    np.testing.assert_allclose(out.f_net, 0.0, atol=1e-9 * (1 + abs(float(out.psi_left))))
    np.testing.assert_allclose(out.psi_left, out.psi_right, rtol=1e-12, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.5, 2.5), st.floats(0.05, 0.8))
def test_obstacle_left_steers_right_and_vice_versa(t, l):
    left = run([[t, l]])
    right = run([[t, -l]])
    assert float(left.f_net) > 0 and float(left.delta_oa) < 0  # left threat: turn right (negative yaw)
    assert float(right.f_net) < 0 and float(right.delta_oa) > 0
    # through the filter: heading reference moves the same way
    assert float(left.theta_ref) < 0 < float(right.theta_ref)


def test_no_obstacles_filter_pulls_to_target():
    out = run([[1.0, 0.5]], mask=[False], theta=0.2, theta_t=1.0)
    assert float(out.f_net) == 0.0
    # eq. 35 with delta_oa = 0: delta_f = kappa_m dt * delta_nom from 0
    np.testing.assert_allclose(out.delta_filtered, CFG.kappa_m * 0.05 * 0.8, rtol=1e-12)
    np.testing.assert_allclose(out.theta_ref, 0.2 + CFG.kappa_m * 0.05 * 0.8, rtol=1e-12)


def test_theta_ref_continuous_as_point_enters_sector():
    # a point sweeping in bearing from outside the sector (90 deg) to inside (30 deg) at 1.5 m
    bearings = np.deg2rad(np.linspace(90, 30, 2001))
    pts = np.stack([1.5 * np.cos(bearings), 1.5 * np.sin(bearings)], 1)
    refs = jax.vmap(lambda p: run(p[None]).theta_ref)(jnp.asarray(pts))
    jumps = np.abs(np.diff(np.asarray(refs)))
    assert jumps.max() < 1e-3, jumps.max()
    assert float(refs[0]) == 0.0 and float(refs[-1]) < -1e-4  # outside: no effect; inside: steers right
    # as a point crosses the heading ray (left to right) F_net changes sign continuously, though
    # steeply (a point dead ahead is the tie): refining the sampling shrinks the largest jump
    def max_jump(n):
        lat = np.linspace(0.05, -0.05, n)
        f = jax.vmap(lambda l: run(jnp.array([[1.0, l]])).f_net)(jnp.asarray(lat))
        return np.abs(np.diff(np.asarray(f))).max()

    coarse, fine = max_jump(1001), max_jump(10001)
    assert fine < 0.2 * coarse, (coarse, fine)
    assert coarse < 0.05


def test_wall_dead_ahead_steers_toward_its_shorter_side():
    # a wall across the heading at 1.2 m, reaching 1.5 m to the left and 0.8 m to the right:
    # the free way round is on the right, so VICG must steer right (negative delta_oa)
    lat = np.arange(-0.8, 1.5, 0.01)
    wall = np.stack([np.full_like(lat, 1.2), lat], 1)
    out = run(wall)
    assert float(out.psi_left) > float(out.psi_right)
    assert float(out.delta_oa) < -0.05
    out_m = run(wall * np.array([1.0, -1.0]))
    np.testing.assert_allclose(out_m.delta_oa, -out.delta_oa, atol=1e-12)


def test_bounded_influences_and_nan_safety():
    pts = np.stack([np.linspace(0.5, 3, 181), np.linspace(-0.2, 0.2, 181)], 1)
    out = run(pts)
    bound = np.exp(CFG.exp_cap)
    assert 0 <= float(out.psi_left) <= bound and 0 <= float(out.psi_right) <= bound
    assert abs(float(out.delta_oa)) < np.pi / 2
    bad = pts.copy()
    bad[3] = np.nan
    mask = np.isfinite(bad).all(1)
    out2 = run(np.where(np.isfinite(bad), bad, 0.0), mask)
    assert np.isfinite(float(out2.theta_ref))


def test_target_azimuth():
    # camera looking along world +x (optical z -> world x, x -> -y, y -> -z)
    wRc = jnp.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    np.testing.assert_allclose(vicg.target_azimuth(wRc, jnp.array([0.0, 0.0])), 0.0, atol=1e-12)
    # centroid to the right in the image (x > 0) is to the right in the world (negative azimuth)
    np.testing.assert_allclose(vicg.target_azimuth(wRc, jnp.array([1.0, 0.3])), -np.pi / 4, atol=1e-12)
