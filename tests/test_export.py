"""Bundles and the online controller (covg_jax/export.py): refusals naming what is wrong, the
committed-bundle loader, lidar conversions, and step-by-step reproduction of the training-side
controller's inputs (float64, 1e-6) through both the parameter path and the serialized function."""

import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.control import controller as ctl
from covg_jax import export
from covg_jax.model import lidar
from covg_jax.sim import episode as sim
from covg_jax.config import replace, resolve_config
from covg_jax.model.scene import scene_from_config

CFG = replace(resolve_config("paper_sim"), **{"lidar.num_beams": 31, "controller.horizon": 4})


def _trained_like(cfg, dtype=jnp.float64):
    """Parameters away from the defaults (as training leaves them): P_risk != P_safe, moved RBF."""
    p = ctl.init_params(cfg, dtype)
    rng = np.random.default_rng(0)
    A = rng.normal(size=(8, 8)) * 0.3
    return p.replace(
        critic=p.critic.replace(L_risk=jnp.asarray(A + A.T, dtype), L_safe=jnp.asarray(0.5 * np.eye(8), dtype)),
        rbf=p.rbf.replace(weights=p.rbf.weights + jnp.asarray(rng.normal(size=p.rbf.weights.shape), dtype)),
    )


@pytest.fixture
def bundle(tmp_path):
    return export.write_bundle(tmp_path / "b", CFG, _trained_like(CFG), with_function=False)


def test_bundle_round_trip(bundle):
    man, cfg, params = export.load_bundle(bundle)
    assert man["format_version"] == export.FORMAT_VERSION and man["library_version"]
    assert cfg == CFG
    for a, b in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(_trained_like(CFG))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(man["arrays"]) == set(export.PARAM_NAMES)
    assert man["arrays"]["rbf.centres"] == {"shape": [16, 4], "dtype": "float64"}
    with np.load(bundle / "params.npz", allow_pickle=False) as z:  # plain arrays, no pickle
        assert sorted(z.files) == sorted(export.PARAM_NAMES)


def _edit_manifest(bundle, fn):
    man = json.loads((bundle / "manifest.json").read_text())
    fn(man)
    (bundle / "manifest.json").write_text(json.dumps(man))


def _rewrite_npz(bundle, fn):
    with np.load(bundle / "params.npz") as z:
        arrays = {k: z[k] for k in z.files}
    fn(arrays)
    np.savez(bundle / "params.npz", **arrays)


def test_wrong_format_version_is_refused(bundle):
    _edit_manifest(bundle, lambda m: m.update(format_version=export.FORMAT_VERSION + 1))
    with pytest.raises(export.BundleError, match=rf"format_version {export.FORMAT_VERSION + 1} is not supported"):
        export.load_bundle(bundle)


@pytest.mark.parametrize("version", [1, 2])
def test_an_older_bundle_is_refused_with_the_upgrade_command_and_upgrades_to_the_same_controller(bundle, version):
    """Format 1 (before the context map, D10) and 2 (before its motion feature and affine part,
    D11): refused with a hint; ``upgrade_bundle`` keeps every old array, adds what the newer format
    has (neutral: the 8-feature map's own centre column, a zero affine part) and loads to the same
    parameters."""
    from covg_jax import bundle as bundle_mod

    man0, cfg0, p0 = export.load_bundle(bundle)
    man = json.loads((bundle / "manifest.json").read_text())
    names = export.PARAM_NAMES[:6] if version == 1 else export.PARAM_NAMES[:10]
    with np.load(bundle / "params.npz") as z:
        old = {k: z[k] for k in names}
    if version == 2:
        old["ctx.centres"] = old["ctx.centres"][:, :7]  # the 7-feature map
    old["rbf.weights"] = old["rbf.weights"] + 1.0 / 3.0  # float64 values a float32 round trip would change
    np.savez(bundle / "params.npz", **old)
    man.update(format_version=version, content_sha256=export.arrays_hash(old, names), functions={},
               arrays={k: {"shape": list(old[k].shape), "dtype": str(old[k].dtype)} for k in old})
    (bundle / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(export.BundleError, match=rf"format_version {version} is not supported .*upgrade"):
        export.load_bundle(bundle)
    bundle_mod.upgrade_bundle(bundle)
    man1, _, p1 = export.load_bundle(bundle)
    assert man1["source"]["upgraded_from_format"][-1] == version
    p0 = p0.replace(rbf=p0.rbf.replace(weights=jnp.asarray(old["rbf.weights"], jnp.float64)))
    for a, b in zip(jax.tree_util.tree_leaves(p0), jax.tree_util.tree_leaves(p1)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_missing_array_is_refused(bundle):
    _rewrite_npz(bundle, lambda a: a.pop("critic.L_safe"))
    with pytest.raises(export.BundleError, match=r"missing array 'critic.L_safe'"):
        export.load_bundle(bundle)


def test_changed_shape_is_refused(bundle):
    _rewrite_npz(bundle, lambda a: a.update({"rbf.weights": np.zeros(17)}))
    with pytest.raises(export.BundleError, match=r"array 'rbf.weights' has shape \(17,\), the manifest says \(16,\)"):
        export.load_bundle(bundle)
    # a shape the manifest agrees with but the config does not
    _edit_manifest(bundle, lambda m: m["arrays"]["rbf.weights"].update(shape=[17]))
    with pytest.raises(export.BundleError, match=r"'rbf.weights' has shape \(17,\), the config implies \(16,\)"):
        export.load_bundle(bundle)


def test_wrong_hash_is_refused(bundle):
    _rewrite_npz(bundle, lambda a: a.update({"rbf.bias": a["rbf.bias"] + 1e-9}))
    with pytest.raises(export.BundleError, match=r"content hash mismatch"):
        export.load_bundle(bundle)


def test_changed_or_unhashed_config_is_refused(bundle):
    """The manifest config is hash-protected: a valid-looking edit (another focal length) or a
    removed hash is refused, not loaded with the edited config."""
    _edit_manifest(bundle, lambda m: m["config"]["camera"].__setitem__("fx", m["config"]["camera"]["fx"] * 1.1))
    with pytest.raises(export.BundleError, match="config hash mismatch"):
        export.load_bundle(bundle)
    _edit_manifest(bundle, lambda m: m.pop("config_sha256"))
    with pytest.raises(export.BundleError, match="no config_sha256"):
        export.load_bundle(bundle)


def test_missing_manifest_and_function_are_refused(bundle):
    with pytest.raises(export.BundleError, match="no serialized function"):
        export.load_function(bundle)
    (bundle / "manifest.json").unlink()
    with pytest.raises(export.BundleError, match=r"manifest.json missing"):
        export.load_bundle(bundle)


def test_default_params_matches_config(tmp_path):
    export.write_bundle(tmp_path / "ck" / "tiny", CFG, _trained_like(CFG), with_function=False)
    p = export.default_params(CFG, jnp.float32, directory=tmp_path / "ck")
    assert p is not None and p.rbf.weights.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(p.critic.L_risk), np.asarray(_trained_like(CFG).critic.L_risk), rtol=1e-6)
    # sim.steps / seeds / controller name do not matter; the controller's settings do
    assert export.default_params(replace(CFG, **{"sim.steps": 17, "sim.seed": 3}), directory=tmp_path / "ck") is not None
    assert export.default_params(replace(CFG, **{"controller.qp.max_iter": 40}), directory=tmp_path / "ck") is not None
    assert export.default_params(replace(CFG, **{"controller.horizon": 5}), directory=tmp_path / "ck") is None
    assert export.default_params(replace(CFG, **{"controller.q_theta": 0.0}), directory=tmp_path / "ck") is None
    assert export.default_params(replace(CFG, **{"controller.adp.enabled": False}), directory=tmp_path / "ck") is None
    assert export.default_params(CFG, directory=tmp_path / "none") is None
    # sensor noise is a condition, not what the parameters are for (bundle.CONDITION_KEYS): the
    # realistic family's 1 cm of range noise and 1 px of pixel noise keep the bundle; the lidar's
    # beams and sim.dt do not
    assert export.default_params(replace(CFG, **{"lidar.range_noise_std": 0.01, "sim.pixel_noise_std": 1.0}), directory=tmp_path / "ck") is not None
    assert export.default_params(replace(CFG, **{"lidar.num_beams": CFG.lidar.num_beams + 2}), directory=tmp_path / "ck") is None
    assert export.default_params(replace(CFG, **{"sim.dt": 2 * CFG.sim.dt}), directory=tmp_path / "ck") is None


def test_committed_bundle_loads_for_paper_sim():
    cfg = resolve_config("paper_sim")
    if not any(export.CHECKPOINTS_DIR.glob("*/manifest.json")):
        pytest.skip("no committed bundle")
    # the committed bundle is trained for the default covg_mpc (docs/training.md); paper A's method as
    # printed (a different guidance, so a different config) gets the untrained defaults
    from covg_jax.control import controllers

    p = export.default_params(controllers.configure(cfg, "covg_mpc"), jnp.float32)
    assert p is not None
    assert p.rbf.centres.shape == (cfg.controller.adp.num_centres, 4)
    assert all(np.isfinite(np.asarray(a)).all() for a in jax.tree_util.tree_leaves(p))
    assert export.default_params(controllers.configure(cfg, "covg_mpc_paper"), jnp.float32) is None


def test_lidar_points_and_ranges_give_the_simulated_scan():
    cfg = CFG
    scene = scene_from_config(cfg, jnp.float64)
    x = scene.start_state
    obs, _ = sim.sense(cfg, scene, x, jnp.zeros(()), jax.random.PRNGKey(0))
    sc = export.scan_from_ranges(cfg, np.asarray(obs.lidar.ranges))
    for f in ("angles", "ranges", "hit", "points"):
        np.testing.assert_allclose(np.asarray(getattr(sc, f)), np.asarray(getattr(obs.lidar, f)), atol=1e-12)
    hit = np.asarray(obs.lidar.hit)
    pts = np.asarray(obs.lidar.points)[hit] - np.asarray([cfg.lidar.offset_x, 0.0])
    r = export.ranges_from_points(cfg, pts)
    np.testing.assert_allclose(r, np.asarray(obs.lidar.ranges), atol=1e-9)
    with pytest.raises(ValueError, match="lidar_ranges: 5 beams"):
        export.scan_from_ranges(cfg, np.ones(5))


@functools.lru_cache(maxsize=1)
def _recorded_episode(steps=12):
    """A training-side episode: ``sim.rollout`` (the lax.scan used by sweeps) in float64."""
    jax.config.update("jax_enable_x64", True)
    params = _trained_like(CFG)
    scene = scene_from_config(CFG, jnp.float64)
    traj, _ = sim.rollout(CFG, params, scene, jax.random.PRNGKey(0), steps)
    return params, scene, traj


# the sensor model jitted once (op by op it compiles a few hundred tiny programs)
_sense = jax.jit(functools.partial(sim.sense, CFG))


# the parameter path in the slow tier: tests/test_guard.py drives OnlineController on it in the fast suite
@pytest.mark.parametrize("use_function", [pytest.param(False, marks=pytest.mark.slow), True], ids=["parameter-path", "serialized-function"])
def test_bundle_reproduces_training_side_inputs(tmp_path_factory, use_function):
    params, scene, traj = _recorded_episode()
    d = tmp_path_factory.getbasetemp() / "repro_bundle"
    if not (d / "manifest.json").exists():
        export.write_bundle(d, CFG, params, dtype="float64", with_function=True)
    oc = export.OnlineController.load(d, use_function=use_function)
    assert (oc.exported is not None) == use_function
    assert oc.params.rbf.weights.dtype == jnp.float64
    n = int(traj.u.shape[0])
    assert bool(np.all(np.asarray(traj.active)))
    errs = []
    for k in range(n):
        x = np.asarray(traj.states[k])
        obs, _ = _sense(scene, traj.states[k], jnp.asarray(k * CFG.sim.dt), jax.random.PRNGKey(k))
        u = oc.step(np.asarray(obs.s), x[3:], timestamp=100.0 + k * CFG.sim.dt, base_pose=x[:3],
                    lidar_ranges=np.asarray(obs.lidar.ranges), visible=np.asarray(obs.visible))
        errs.append(np.max(np.abs(u - np.asarray(traj.u[k]))))
    assert max(errs) < 1e-6, errs
    assert np.max(np.abs(np.asarray(traj.u))) > 1e-2  # the episode does move
    # TD kept adapting the critic online
    P_risk, _ = oc.critic
    assert not np.allclose(P_risk, np.asarray(jax.scipy.linalg.expm(params.critic.L_risk)), atol=1e-10)
    # reset starts a new episode: the first input again
    oc.reset()
    obs, _ = _sense(scene, traj.states[0], jnp.zeros(()), jax.random.PRNGKey(0))
    x = np.asarray(traj.states[0])
    u0 = oc.step(np.asarray(obs.s), x[3:], timestamp=0.0, base_pose=x[:3], lidar_ranges=np.asarray(obs.lidar.ranges))
    np.testing.assert_allclose(u0, np.asarray(traj.u[0]), atol=1e-6)
    # a repeated timestamp is skipped: the applied input is held (covg_jax.guard)
    u_rep = oc.step(np.asarray(obs.s), x[3:], timestamp=0.0, base_pose=x[:3], lidar_ranges=np.asarray(obs.lidar.ranges))
    np.testing.assert_array_equal(u_rep, u0)
    assert oc.status.level == "degraded" and oc.status.reasons == ("timestamp_repeated",)


def test_wrong_function_hash_is_refused(tmp_path_factory):
    d = tmp_path_factory.getbasetemp() / "repro_bundle"
    if not (d / "manifest.json").exists():
        pytest.skip("runs after the reproduction test")
    bad = tmp_path_factory.mktemp("badfn")
    import shutil

    shutil.copytree(d, bad / "b")
    f = bad / "b" / "step_float64.jaxexport"
    blob = bytearray(f.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    f.write_bytes(bytes(blob))
    with pytest.raises(export.BundleError, match="serialized function 'step_float64.jaxexport' hash mismatch"):
        export.OnlineController.load(bad / "b", use_function=True)


def test_committed_bundle_deploys_the_shipped_qp_solver():
    """The online controller runs the bundle's config as written: the committed bundle must carry the
    shipped QP settings (2026-12-24: the D11 format upgrade had restored the format-1 manifest's
    interior-point backend, and the online step ran 5 ms instead of 1.6)."""
    from covg_jax.config import resolve_config

    man = export.read_manifest("checkpoints/paper_sim")
    assert man["config"]["controller"]["qp"]["backend"] == resolve_config("paper_sim").controller.qp.backend
