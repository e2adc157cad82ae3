"""Failure reasons (sim.REASONS): one constructed episode per reason ends in that reason and no
other; SPL and the worst-episode ranking (scoring.py)."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from covg_jax.sim import scoring, episode as sim
from covg_jax.control.baselines import common
from covg_jax.config import replace, resolve_config
from covg_jax.model.scene import point_gimbal, scene_from_config

CFG = replace(resolve_config("paper_sim"), **{"lidar.num_beams": 61})
EMPTY = scene_from_config(CFG).replace(circle_mask=jnp.zeros(8, bool), polygon_mask=jnp.zeros(8, bool))


def constant_input(u):
    u = jnp.asarray(u, jnp.float32)

    def step(p, c, o, sc):
        return u, c, common.info(CFG, jnp.float32)

    return step


@functools.partial(jax.jit, static_argnums=(2, 3))
def _run(scene, u, steps, _tag):
    cfg = replace(CFG, **{"controller.name": "ibvs"})  # its state is carried untouched by the constant input
    head, outs, carry = sim._episode(cfg, None, scene, jax.random.PRNGKey(0), steps, controller_step=constant_input(u))
    return sim._metrics(CFG, scene, head, outs, carry)


def run(scene, u, steps=200):
    return _run(scene, jnp.asarray(u, jnp.float32), steps, 0)


def facing(scene, xy, heading):
    """``scene`` with the start at ``xy``/``heading`` and the gimbal pointed at the target."""
    st = jnp.asarray([xy[0], xy[1], heading, 0.0, 0.0], jnp.float32)
    return scene.replace(start_state=point_gimbal(CFG, st, scene.target_points))


def goal_xy():
    return np.asarray(EMPTY.desired_state[:2])


def with_box(scene, center, size, yaw=0.0):
    from covg_jax.model.scene import box_vertices, pad_polygon

    poly = jnp.asarray(pad_polygon(box_vertices(center, size, yaw), CFG.scene.max_vertices), jnp.float32)
    return scene.replace(polygons=scene.polygons.at[0].set(poly), polygon_mask=scene.polygon_mask.at[0].set(True))


def reason(m) -> str:
    return sim.REASONS[int(m.reason)]


def only(m, name):
    assert reason(m) == name, (reason(m), float(m.final_error_px), float(m.goal_distance_m))
    # exactly one reason: the event flags agree with it
    assert bool(m.success) == (name == "success")
    assert bool(m.collision) == (name == "collision")
    assert bool(m.lost) == (name == "lost")
    assert bool(m.stall) == (name.startswith("stall") or name == "spin")


def test_success():
    sc = EMPTY.replace(start_state=EMPTY.desired_state)
    only(run(sc, [0, 0, 0, 0]), "success")


def test_collision():
    g = goal_xy()
    start = g + np.array([3.0, -2.0])
    sc = with_box(facing(EMPTY, start, np.pi), start + np.array([-1.0, 0.0]), (0.3, 2.0))
    only(run(sc, [0.5, 0, 0, 0]), "collision")


def test_lost():
    sc = facing(EMPTY, goal_xy() + np.array([2.0, -2.0]), 2.4)
    only(run(sc, [0, 0, 1.5, 0]), "lost")


def test_stall_near_goal():
    g = goal_xy()
    sc = facing(EMPTY, g + np.array([0.6, 0.0]), np.pi)
    m = run(sc, [0, 0, 0, 0])
    assert float(m.final_error_px) > CFG.sim.success_px
    only(m, "stall_near_goal")


def test_stall_blocked():
    g = goal_xy()
    start = g + np.array([3.0, -2.0])
    # a wall 0.3 + r_f + 0.1 m ahead: m_c = 0.1 <= blocked_distance
    wall_x = start[0] - (CFG.robot.safety_radius + 0.1 + 0.15)
    sc = with_box(facing(EMPTY, start, np.pi), (wall_x, start[1]), (0.3, 2.0))
    m = run(sc, [0, 0, 0, 0])
    assert float(m.final_corridor_m) <= CFG.sim.blocked_distance
    only(m, "stall_blocked")


def test_stall_open():
    sc = facing(EMPTY, goal_xy() + np.array([3.0, -2.0]), np.pi)
    only(run(sc, [0, 0, 0, 0]), "stall_open")


def test_spin():
    # the base turns in place, the pan counter-rotates so the target stays in view
    sc = facing(EMPTY, goal_xy() + np.array([3.0, -2.0]), 2.4)
    m = run(sc, [0, 0.2, -0.2, 0])
    only(m, "spin")


def test_timeout():
    sc = facing(EMPTY, goal_xy() + np.array([4.0, -3.0]), 2.4)
    m = run(sc, [0.1, 0, 0, 0], steps=40)
    only(m, "timeout")
    assert int(m.steps) == 40


def test_reason_rates_sum_to_one():
    codes = np.array([0, 1, 1, 7, 6, 3])
    r = scoring.reason_rates(codes, np.ones(6, bool))
    assert set(r) == {f"reason_{n}_rate" for n in sim.REASONS}
    assert abs(sum(r.values()) - 1.0) < 1e-12 and abs(r["reason_collision_rate"] - 2 / 6) < 1e-12


def test_spl():
    # success on the oracle's path: 1; a longer path: L*/p; a failure: 0; no oracle path: NaN
    out = scoring.spl([1, 1, 0, 1], [5.0, 10.0, 3.0, 4.0], [5.0, 5.0, 5.0, np.inf])
    np.testing.assert_allclose(out[:3], [1.0, 0.5, 0.0])
    assert np.isnan(out[3])
    # a path shorter than L* (the grid overestimates a little) never gives SPL > 1
    assert scoring.spl([1], [4.9], [5.0])[0] == 1.0


def test_worst_indices_failures_first():
    class M:
        valid = np.array([True, True, True, True, False])
        reason = np.array([sim.REASON_CODE[r] for r in ("success", "timeout", "collision", "success", "collision")])
        final_error_px = np.array([50.0, 5.0, 1.0, 80.0, 999.0])

    idx = scoring.worst_indices(M, 3)
    np.testing.assert_array_equal(idx, [2, 1, 3])  # collision, timeout, then the worst success


@pytest.mark.parametrize("name", ["oracle"])
def test_oracle_spl_is_one_on_a_straight_free_scene(name):
    from covg_jax.control import controller as ctl

    cfg = CFG
    sc = facing(EMPTY, goal_xy() + np.array([2.0, 0.0]), np.pi)
    traj, m = sim.rollout(replace(cfg, **{"controller.name": name}), ctl.init_params(cfg), sc, jax.random.PRNGKey(0))
    batch = jax.tree_util.tree_map(lambda a: a[None], sc)
    solvable, L = scoring.oracle_references(cfg, batch)
    assert bool(m.success) and bool(solvable[0])
    s = scoring.spl(np.asarray(m.success)[None], np.asarray(m.path_length_m)[None], L)
    assert s[0] >= 0.99, (float(m.path_length_m), L)
