"""The context-map stage (learn/stage_context.py): gradients of the closed-loop objective through
windows of the sweeps' loop against finite differences, the learned entries alone move through
the shared training loop, and its settings are checked by the strict loader."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.config import ConfigError
from covg_jax.control import context, controller as ctl
from covg_jax.learn import buffers, rollout, stage_context, train
from covg_jax.learn.settings import load_train_config
from covg_jax.sim import sweep

TINY = Path(__file__).resolve().parent.parent / "configs" / "train_tiny.yaml"
SETS = ["train.mode=context", "train.context.window=4", "train.context.batch=4", "train.context.updates=2"]


@pytest.fixture(scope="module")
def x64():
    prev = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", prev)


def test_window_gradient_matches_central_differences(x64):
    """d J / d A[m_motion, :] through 4 closed-loop steps of 4 slots (the controller, guidance, QP
    VJP and plant), against central differences: the derivative of a converged goal estimate's
    trust-region norm was 0/0 (NaN) before (control/goal.py)."""
    cfg, tc, _ = load_train_config(TINY, SETS)
    params = buffers.cast_params(ctl.init_params(cfg, jnp.float32), jnp.float64)
    scenes = sweep.make_scenes(cfg, 4, 11, False, jnp.float64)
    slots = rollout.initial_slots(cfg, params, scenes, jax.random.PRNGKey(0))
    slots, _ = rollout.run_windows(cfg, tc, params, slots, 6, 4)  # a few steps in: the goal estimate converged
    slots = rollout.with_critic(jax.tree_util.tree_map(lambda a: a[:4], slots), params.critic)
    row = context.FEATURES.index("m_motion")

    def J(theta):
        c = params.context
        return stage_context.window_objective(cfg, tc, params, c.replace(linear=c.linear.at[row].set(theta)), slots)[0]

    th = jnp.asarray([0.1, 0.2, 0.3, 0.1, -0.2])
    g = np.asarray(jax.jit(jax.grad(J))(th))
    Jj = jax.jit(J)
    h = 1e-5
    fd = np.array([(float(Jj(th.at[i].add(h))) - float(Jj(th.at[i].add(-h)))) / (2 * h) for i in range(th.shape[0])])
    assert np.all(np.isfinite(g)) and np.any(np.abs(g) > 1e-5)
    np.testing.assert_allclose(g, fd, rtol=1e-3, atol=1e-8)


def test_the_stage_moves_only_its_entries_through_the_shared_loop(tmp_path, x64):
    """``schedules`` / ``features`` / ``learn_bias`` select what moves: two updates of the shared
    loop (buffers, validation, checkpoints) leave the bias and every other entry where they start,
    with no update skipped on a non-finite gradient."""
    cfg, tc, raw = load_train_config(TINY, SETS + ["train.context.schedules=[speed, heading]", "train.context.features=[m_motion, m_err]",
                                                   "train.context.learn_bias=false"])
    s = train.train(cfg, tc, tmp_path / "ctx", raw=raw, progress=False)
    assert s["stages"]["context"]["updates"] == 2
    curves = (tmp_path / "ctx" / "curves_context.csv").read_text().splitlines()
    head = curves[0].split(",")
    skipped = [r.split(",")[head.index("skipped")] for r in curves[1:] if r.split(",")[head.index("skipped")]]
    assert skipped == ["False", "False"], curves
    ctx0 = ctl.init_params(cfg, jnp.float32).context
    ctx = s["params"].context
    np.testing.assert_array_equal(np.asarray(ctx.bias), np.asarray(ctx0.bias))
    np.testing.assert_array_equal(np.asarray(ctx.weights), np.asarray(ctx0.weights))
    np.testing.assert_array_equal(np.asarray(ctx.centres), np.asarray(ctx0.centres))
    moved = np.asarray(ctx.linear) != np.asarray(ctx0.linear)
    allowed = np.zeros_like(moved)
    allowed[np.ix_([context.FEATURES.index("m_motion"), context.FEATURES.index("m_err")],
                   [context.SCHEDULES.index("speed"), context.SCHEDULES.index("heading")])] = True
    assert moved.any() and not (moved & ~allowed).any(), moved


@pytest.mark.parametrize("key, value", [("schedules", "[goal_gian]"), ("features", "[]"), ("lr", "0"), ("window", "abc")])
def test_bad_stage_settings_are_refused_naming_the_key(key, value):
    with pytest.raises(ConfigError) as e:
        load_train_config(TINY, SETS + [f"train.context.{key}={value}"])
    msg = str(e.value)
    assert f"train.context.{key}" in msg and "\n" not in msg


def test_the_settings_section_round_trips():
    _, tc, _ = load_train_config(TINY, SETS)
    assert tc.stages() == ("context",) and tc.context.window == 4
    assert tc.context.schedules == context.SCHEDULES and tc.context.features == context.FEATURES and tc.context.learn_bias
    assert train.load_train_config(TINY, SETS)[1] == dataclasses.replace(tc)
