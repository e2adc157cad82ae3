"""Paper B model: eq. B4 against autodiff of the projection, the Euler model (eq. B6), the SE(3)
simulator, the disturbances (eq. B10-B11), the PnP initial pose and the config errors."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.config import ConfigError
from covg_jax.nmpc import closed_loop as cl
from covg_jax.nmpc import model
from covg_jax.nmpc.config import config_from_dict, load_paper_b, replace


def _random_state(key, dtype=jnp.float64):
    k1, k2, k3 = jax.random.split(key, 3)
    R = model.rotvec_to_rot(0.3 * jax.random.normal(k1, (3,), dtype))
    t = jnp.asarray([0.0, 0.0, -0.6], dtype) + 0.1 * jax.random.normal(k2, (3,), dtype)
    wP = model.target_points(0.2, dtype) + 0.02 * jax.random.normal(k3, (4, 3), dtype)
    return model.CameraState(wRc=R, wtc=t, wP=wP)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("lam", [1.0, 0.7])
def test_interaction_matrix_is_the_jvp_of_the_projection(seed, lam):
    """eq. B4: d/dt s(exp(t V) applied to the camera) at t = 0 equals L(s, z) V."""
    key = jax.random.PRNGKey(seed)
    st = _random_state(key)
    V = jax.random.normal(jax.random.fold_in(key, 1), (6,), jnp.float64)
    s, z = model.observe(st, lam)

    def feats(t):
        return model.observe(model.move_camera(st, V, t), lam)[0]

    _, ds = jax.jvp(feats, (jnp.float64(0.0),), (jnp.float64(1.0),))
    np.testing.assert_allclose(ds, model.interaction(s, z, lam) @ V, rtol=1e-10, atol=1e-12)


def test_point_motion_matches_eq_b2():
    """eq. B2: a fixed point seen from the moving camera obeys dP/dt = -Omega x P - T."""
    st = _random_state(jax.random.PRNGKey(3))
    V = jnp.asarray([0.1, -0.2, 0.05, 0.3, -0.1, 0.2])
    cP0 = model.camera_points(st)
    _, dP = jax.jvp(lambda t: model.camera_points(model.move_camera(st, V, t)), (0.0,), (1.0,))
    want = -jnp.cross(V[3:], cP0) - V[:3]
    np.testing.assert_allclose(dP, want, atol=1e-12)


def test_se3_exp_matches_matrix_exponential():
    for seed in range(4):
        xi = jax.random.normal(jax.random.PRNGKey(seed), (6,), jnp.float64) * (10.0 ** -seed)
        R, t = model.se3_exp(xi)
        T = jnp.zeros((4, 4)).at[:3, :3].set(model.hat(xi[3:])).at[:3, 3].set(xi[:3])
        E = jax.scipy.linalg.expm(T)
        np.testing.assert_allclose(R, E[:3, :3], atol=1e-12)
        np.testing.assert_allclose(t, E[:3, 3], atol=1e-12)


def test_euler_model_is_first_order_accurate():
    """eq. B6 with the true depths: one-step error against the exact SE(3) motion is O(dt^2)."""
    st = _random_state(jax.random.PRNGKey(7))
    V = jnp.asarray([0.2, 0.1, -0.15, 0.2, -0.2, 0.1])
    s, z = model.observe(st, 1.0)
    errs = []
    for dt in (0.04, 0.02, 0.01):
        exact = model.observe(model.move_camera(st, V, dt), 1.0)[0]
        e = model.euler_step(s, V, z, dt, 1.0)
        np.testing.assert_allclose(e, s + dt * model.interaction(s, z, 1.0) @ V, atol=1e-15)
        errs.append(float(jnp.linalg.norm(exact - e)))
    assert 3.5 < errs[0] / errs[1] < 4.5 and 3.5 < errs[1] / errs[2] < 4.5


def test_rollout_repeats_the_euler_step_and_model_depths():
    s = jnp.asarray(load_paper_b().model.s_init)
    z = model.model_depths("constant", jnp.asarray([0.6, 0.7, 0.65, 0.62]), 0.5)
    np.testing.assert_array_equal(z, jnp.full(4, 0.5))
    Vs = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (5, 6), jnp.float64)
    S = model.rollout(s, Vs, z, 0.04, 1.0)
    x = s
    for k in range(5):
        x = model.euler_step(x, Vs[k], z, 0.04, 1.0)
        np.testing.assert_allclose(S[k], x, atol=1e-15)
    with pytest.raises(ValueError, match="z_model"):
        model.model_depths("estimated", z, 0.5)


def test_feature_disturbance_enters_additively():
    """eq. B10-B11: the 'features' disturbance displaces the points so that s' = f_true(s, V) + xi."""
    st = _random_state(jax.random.PRNGKey(2))
    V = jnp.asarray([0.1, 0.0, 0.1, 0.0, 0.1, 0.0])
    xi = 0.01 * model.sample_directions(jax.random.PRNGKey(5), 1, 8, jnp.float64)[0]
    _, (s1, _) = model.sim_step(st, V, xi, 0.04, 1.0, "features")
    s_nom = model.observe(model.move_camera(st, V, 0.04), 1.0)[0]
    np.testing.assert_allclose(s1 - s_nom, xi, atol=1e-14)


def test_twist_disturbance_has_the_requested_norm():
    st = _random_state(jax.random.PRNGKey(4))
    V = jnp.asarray([0.2, -0.1, 0.0, 0.1, 0.2, -0.2])
    d = model.sample_directions(jax.random.PRNGKey(1), 3, 6, jnp.float64)
    np.testing.assert_allclose(jnp.linalg.norm(d, axis=1), 1.0, atol=1e-14)
    for k in range(3):
        w = model.scale_twist_disturbance(st, V, d[k], 0.017, 0.04, 1.0)
        _, (s1, _) = model.sim_step(st, V, w, 0.04, 1.0, "twist")
        s_nom = model.observe(model.move_camera(st, V, 0.04), 1.0)[0]
        assert abs(float(jnp.linalg.norm(s1 - s_nom)) - 0.017) < 1e-9
    with pytest.raises(ValueError, match="disturbance"):
        model.sim_step(st, V, w, 0.04, 1.0, "wind")


def test_pnp_initial_pose_reproduces_the_printed_features():
    cfg = load_paper_b()
    st, info = cl.pnp_initial_pose(cfg)
    s, z = model.observe(st, cfg.model.lam)
    np.testing.assert_allclose(s - jnp.asarray(cfg.model.s_init), info["residual"], atol=1e-12)
    assert info["residual_norm"] < 1e-3
    assert np.all(np.asarray(z) > 0.5)
    # the desired pose gives s*
    sd, zd = model.observe(cl.desired_state(cfg), cfg.model.lam)
    np.testing.assert_allclose(sd, cfg.model.s_star, atol=1e-14)
    np.testing.assert_allclose(zd, cfg.model.z_star, atol=1e-14)


def test_config_errors_name_the_field_and_value():
    cfg = load_paper_b()
    with pytest.raises(ConfigError, match=r"nmpc\.horizon.*0"):
        replace(cfg, **{"nmpc.horizon": 0})
    with pytest.raises(ConfigError, match=r"model\.s_star"):
        replace(cfg, **{"model.s_star": [0.1, 0.2]})
    with pytest.raises(ConfigError, match=r"model\.s_init\[1\].*0\.9"):
        replace(cfg, **{"model.s_init": [0.0, 0.9, 0, 0, 0, 0, 0, 0]})
    with pytest.raises(ConfigError, match=r"nmpc\.tightening_cf"):
        replace(cfg, **{"nmpc.tightening_cf": "magic"})
    with pytest.raises(ConfigError, match=r"limits\.u_box"):
        replace(cfg, **{"limits.u_box": [0.5, -0.5]})
    with pytest.raises(ConfigError, match=r"experiment\.stay_window"):
        replace(cfg, **{"experiment.stay_window": 10_000})
    with pytest.raises(ConfigError, match=r"nmpc\.q.*'5'"):
        replace(cfg, **{"nmpc.q": "5"})
    with pytest.raises(ConfigError, match="unknown key"):
        config_from_dict({"model": {}, "extra": 1})
    with pytest.raises(ConfigError, match="no such file"):
        load_paper_b("/nonexistent/paper_b.yaml")
