"""control/packing.py: a pytree kept as one buffer per dtype, and the deployed step built on it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax import bundle
from covg_jax.config import resolve_config
from covg_jax.control import controller as ctl, packing
from covg_jax.model.scene import scene_from_config
from covg_jax.sim import episode as sim


def _tree():
    return {"a": jnp.arange(6.0, dtype=jnp.float32).reshape(2, 3), "b": (jnp.asarray(True), jnp.asarray([3, 4], jnp.int32)),
            "c": jnp.zeros((0,), jnp.float32), "d": jnp.asarray(2.5, jnp.float32)}


def test_pack_unpack_round_trip_host_and_device():
    tree = _tree()
    L = packing.Layout.of(tree)
    assert L.sizes == (7, 1, 2) and [d.name for d in L.dtypes] == ["float32", "bool", "int32"]
    bufs = jax.jit(L.pack)(tree)
    assert [b.shape for b in bufs] == [(7,), (1,), (2,)]
    for packed in (bufs, L.pack_host(tree)):
        for back in (jax.jit(L.unpack)(tuple(jnp.asarray(b) for b in packed)), L.unpack_host(packed)):
            for x, y in zip(jax.tree_util.tree_leaves(tree), jax.tree_util.tree_leaves(back)):
                assert np.shape(x) == np.shape(y) and np.asarray(x).dtype == np.asarray(y).dtype
                np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    host = L.host(bufs)
    np.testing.assert_array_equal(L.leaf(host, "a"), np.asarray(tree["a"]))
    np.testing.assert_array_equal(L.leaf(host, "b.1"), [3, 4])
    view = L.unpack_host(bufs)
    with pytest.raises(ValueError):
        view["a"][0, 0] = 1.0  # read-only views
    with pytest.raises(ValueError, match="structure"):
        L.pack({"a": tree["a"]})
    with pytest.raises(ValueError, match="sizes"):
        L.unpack(bufs[:2])


def test_deployed_step_equals_the_controller_step():
    """The deployed step (bundle.deployed_step: packed carry in and out) gives the pytree step's
    command, state and diagnostics, float64, over a few steps of the paper scene."""
    jax.config.update("jax_enable_x64", True)
    cfg = resolve_config("paper_sim")
    dt = jnp.float64
    scene = scene_from_config(cfg, dt)
    params = ctl.init_params(cfg, dt)
    f, avals, L, (tp, to, n_p, n_o) = bundle.deployed_step(cfg, dt)
    step = jax.jit(lambda p, c, o: ctl.step(cfg, p, c, o, scene.s_star, scene.Z_star))
    fj = jax.jit(f)
    x = scene.start_state
    obs, _ = sim.sense(cfg, scene, x, jnp.zeros((), dt), jax.random.PRNGKey(0))
    cs = ctl.init_state(cfg, params, obs, dt)
    carry = bundle.initial_carry(L, cs)
    assert [(a.shape, a.dtype) for a in carry] == [(a.shape, a.dtype) for a in avals[n_p:n_p + len(carry)]]
    for k in range(4):
        obs, _ = sim.sense(cfg, scene, x, jnp.asarray(k * cfg.sim.dt, dt), jax.random.PRNGKey(k))
        u, cs, info = step(params, cs, obs)
        carry = fj(*jax.tree_util.tree_leaves(params), *carry, *jax.tree_util.tree_leaves(obs), scene.s_star, scene.Z_star)
        u2, cs2, info2 = L.unpack_host(carry)
        np.testing.assert_allclose(u2, np.asarray(u), rtol=0, atol=1e-12)
        for a, b in zip(jax.tree_util.tree_leaves(cs), jax.tree_util.tree_leaves(cs2)):
            np.testing.assert_allclose(np.asarray(b, float), np.asarray(a, float), rtol=0, atol=1e-10)
        assert int(info2["flags"]) == int(info.flags) and int(info2["qp_status"]) == int(info.qp_status)
        assert float(info2["critic_spread"]) >= 0 and float(info2["critic_asym"]) <= 1e-12
        x = sim.plant_step(cfg, x, u)
