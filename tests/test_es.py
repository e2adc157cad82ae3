"""The evolution strategy (learn/es.py) and the context map (control/context.py, D10)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from covg_jax.config import ConfigError, build_dataclass, resolve_config
from covg_jax.control import context
from covg_jax.control import controller as ctl
from covg_jax.learn import es

CFG = resolve_config("paper_sim")


def test_the_neutral_context_map_is_the_hand_tuned_controller():
    sc = context.schedule(context.outputs(context.default_params(32), jnp.full(len(context.FEATURES), 0.3)))
    assert float(sc.terminal_share) == 0.0 and float(sc.clearance) == 0.0
    assert float(sc.speed) == 1.0 and float(sc.goal_gain) == 1.0 and float(sc.heading) == 1.0


@settings(max_examples=25, deadline=None)
@given(name=st.sampled_from(context.SCHEDULES), frac=st.floats(0.02, 0.98))
def test_a_constant_context_sets_each_schedule_to_the_value_asked(name, frac):
    lo, _, hi = context.RANGES[name]
    v = lo + frac * (hi - lo)
    p = context.constant({name: v}, context.default_params(16, dtype=jnp.float64))
    sc = context.schedule(context.outputs(p, jnp.asarray(np.random.default_rng(0).random(len(context.FEATURES)))))
    np.testing.assert_allclose(float(getattr(sc, name)), v, rtol=1e-6, atol=1e-9)
    for other in context.SCHEDULES:
        if other != name:
            assert float(getattr(sc, other)) == context.RANGES[other][1]


def test_schedules_stay_in_their_ranges_for_any_logit():
    o = jnp.asarray(np.random.default_rng(1).normal(0, 50, (1000, 5)))
    sc = jax.vmap(context.schedule)(o)
    for n in context.SCHEDULES:
        lo, _, hi = context.RANGES[n]
        v = np.asarray(getattr(sc, n))
        assert np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12), n


def test_context_features_are_in_the_unit_cube_and_name_the_goal_error_and_motion():
    m = jnp.asarray([0.5, 0.5, 0.5, 0.5])
    near = context.features(m, jnp.asarray(0.0), jnp.asarray(True), jnp.asarray(1.0), jnp.asarray(0.0), jnp.asarray(0.0), 3.0)
    far = context.features(m, jnp.asarray(10.0), jnp.asarray(True), jnp.asarray(9.0), jnp.asarray(500.0), jnp.asarray(5.0), 3.0)
    none = context.features(m, jnp.asarray(jnp.nan), jnp.asarray(False), jnp.asarray(jnp.inf), jnp.asarray(jnp.inf), jnp.asarray(jnp.nan), 3.0)
    for c in (near, far, none):
        assert c.shape == (len(context.FEATURES),)
        assert np.all(np.asarray(c) >= 0) and np.all(np.asarray(c) <= 1)
    assert float(near[7]) == 1.0 and float(far[7]) < 1e-4 and float(none[7]) == 0.0
    assert float(near[4]) == 1.0 and float(far[4]) < 1e-4 and float(none[4]) == 0.0
    assert float(near[6]) == 1.0 and float(far[6]) < 1e-4 and float(none[6]) == 0.0
    assert float(far[5]) == 1.0 and abs(float(near[5]) - 1 / 3) < 1e-6


@pytest.mark.parametrize("what,schedules,features", [("constant", context.SCHEDULES, context.FEATURES),
                                                     ("context", context.SCHEDULES, context.FEATURES),
                                                     ("affine", context.SCHEDULES, context.FEATURES),
                                                     ("affine", ("goal_gain", "speed"), ("m_motion", "m_goal")),
                                                     ("affine_slope", ("goal_gain",), ("m_motion",))])
def test_theta_round_trips_and_the_critic_stays_spd(what, schedules, features):
    form = "slope" if what == "affine_slope" else "ends"
    what = what.replace("_slope", "")
    esc = es.ESConfig(what=what, schedules=schedules, features=features, affine_form=form)
    base = ctl.init_params(CFG, jnp.float64)
    th = np.random.default_rng(2).normal(0, 2, es.theta_size(esc, base))
    p = es.params_of(esc, base, th)
    np.testing.assert_allclose(es.initial_theta(esc, p), th, rtol=1e-12, atol=1e-12)
    from covg_jax.control import adp

    for P in (adp.p_risk(p.critic), adp.p_safe(p.critic)):
        assert np.all(np.linalg.eigvalsh(np.asarray(P)) > 0)
    ns = len(schedules)
    assert es.theta_size(esc, base) == ns + 2 + {"context": 32 * ns, "affine": len(features) * ns, "constant": 0}[what]
    if what == "affine":  # theta's bias entries are the logits at the reference context c = 1
        o = np.asarray(context.outputs(p.context, jnp.ones(len(context.FEATURES), jnp.float64)))
        np.testing.assert_allclose(o[[context.SCHEDULES.index(x) for x in schedules]], th[:ns], rtol=1e-12, atol=1e-12)
        for j, f in enumerate(context.FEATURES):
            if f not in features:
                assert not np.any(np.asarray(p.context.linear[j]))
        if form == "ends":  # the block entries are the logits with that one feature at 0
            for i, f in enumerate(features):
                c = jnp.ones(len(context.FEATURES), jnp.float64).at[context.FEATURES.index(f)].set(0.0)
                o = np.asarray(context.outputs(p.context, c))[[context.SCHEDULES.index(x) for x in schedules]]
                np.testing.assert_allclose(o, th[ns + 2 + i * ns: ns + 2 + (i + 1) * ns], rtol=1e-10, atol=1e-10)
    for i, name in enumerate(context.SCHEDULES):  # the schedules theta does not move stay neutral
        if name not in schedules:
            assert float(p.context.bias[i]) == 0 and not np.any(np.asarray(p.context.weights[:, i]))
            assert not np.any(np.asarray(p.context.linear[:, i]))


def test_centred_ranks_shape_fitness_and_share_ties():
    r = es.centred_ranks(np.array([3.0, 1.0, 2.0, 2.0]))
    np.testing.assert_allclose(r, [0.5, -0.5, 0.0, 0.0])
    assert abs(es.centred_ranks(np.arange(8.0)).sum()) < 1e-12


def test_a_scene_without_an_oracle_path_is_left_out_of_the_fitness_not_a_nan_in_theta():
    """A dense generation of 256 scenes held one scene without an oracle path: its SPL is NaN, and
    it made the fitness, the update and theta NaN for the rest of that run. Such a scene (or a
    rejected draw) now counts for no member; a non-finite fitness skips the update."""
    from types import SimpleNamespace

    esc = build_dataclass(es.ESConfig, {"w_final_error": 0.5}, "es")
    n = 4
    b = SimpleNamespace(run_cfg=CFG, steps=100, oracle_length_m=np.array([2.0, np.inf, 3.0, 2.5]),
                        scored=np.array([True, False, True, False]))  # the 4th: a rejected draw
    m = SimpleNamespace(success=np.array([True, True, False, True]), collision=np.zeros(n, bool),
                        path_length_m=np.array([2.2, 4.0, 1.0, 2.5]), time_to_success_s=np.array([3.0, 4.0, np.nan, 2.0]),
                        final_error_px=np.array([2.0, 1.0, np.nan, 3.0]))
    r = es.rewards_of(esc, b, m)
    assert np.isnan(r["reward"][1]) and np.isnan(r["reward"][3]) and np.all(np.isfinite(r["reward"][[0, 2]]))
    fit, succ = es.fitness(r)
    assert fit == pytest.approx(np.mean(r["reward"][[0, 2]])) and succ == 0.5
    # the first scene: success + SPL 2 / 2.2 + the time term (1 - 3 / 5 s) - 0.5 x (2 px / 10 px)
    assert r["reward"][0] == pytest.approx(1 + 2 / 2.2 + (1 - 3.0 / 5.0) - 0.5 * 0.2)
    assert np.all(np.isnan(es.fitness({**r, "scored": np.zeros(n, bool)})))
    eps = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    assert es.es_gradient(np.array([1.0, np.nan, 0.0, 0.5]), eps, 0.5, "centered") is None
    g = es.es_gradient(np.array([1.0, 0.0, 0.0, 0.0]), eps, 0.5, "centered")  # member 0 best: step along +e0
    np.testing.assert_allclose(g, [-(0.75 + 0.25) / 2.0, 0.0])


@pytest.mark.parametrize("field,value,word", [("population", 3, "even"), ("what", "both", "what"), ("sigma", 0.0, "sigma"),
                                              ("schedules", ["goal_gain", "nosuch"], "es.schedules"), ("schedules", [], "es.schedules"),
                                              ("features", ["m_motion", "m_motion"], "es.features"), ("shaping", "zscore", "shaping")])
def test_es_config_is_strict(field, value, word):
    with pytest.raises(ConfigError, match=word):
        build_dataclass(es.ESConfig, {field: value}, "es")
    with pytest.raises(ConfigError, match="es.unknown"):
        build_dataclass(es.ESConfig, {"unknown": 1}, "es")


@pytest.mark.slow
def test_es_resume_equals_uninterrupted_and_writes_curves(tmp_path):
    """Two generations in one call, and one generation + --resume for the second: the same theta
    bit for bit (the scenes, perturbations and Adam state are functions of the seed and generation)."""
    from covg_jax.config import replace

    cfg = replace(CFG, **{"sim.steps": 20})
    dists = [es.Distribution("random", cfg), es.Distribution("random2", cfg)]
    esc = es.ESConfig(what="constant", generations=2, population=2, scenes=2, val_scenes=2, val_every=1)
    full = es.train_es(dists, esc, tmp_path / "full", progress=False)
    assert not full["interrupted"] and full["generations"] == 2
    part = es.train_es(dists, esc, tmp_path / "part", progress=False, stop_after=1)
    assert part["interrupted"] and part["generations"] == 1
    with pytest.raises(ConfigError, match="--resume"):
        es.train_es(dists, esc, tmp_path / "part", progress=False)
    res = es.train_es(dists, esc, tmp_path / "part", progress=False, resume=True)
    assert not res["interrupted"] and res["generations"] == 2
    a = json.loads((tmp_path / "full" / "theta.json").read_text())["theta"]
    b = json.loads((tmp_path / "part" / "theta.json").read_text())["theta"]
    assert a == b
    assert (tmp_path / "full" / "curves.png").exists() and (tmp_path / "full" / "curves.csv").exists()


@pytest.mark.parametrize("text,word", [
    ("families: [random]\nes: {population: 3}\n", "es.population"),
    ("families: [random]\nes: {}\nbogus: 1\n", "bogus"),
    ("families: []\nes: {}\n", "families"),
    ("families: [nosuchfamily]\nes: {}\n", "nosuchfamily"),
    ("families: [random]\noverrides: {controller.horizonn: 5}\nes: {}\n", "horizonn"),
])
def test_a_bad_es_training_file_is_one_line_error(tmp_path, capsys, text, word):
    from covg_jax import cli

    f = tmp_path / "es.yaml"
    f.write_text(text)
    assert cli.main(["train", str(f), "--out", str(tmp_path / "out"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and word in err[0], err


def test_a_gated_context_acts_only_where_its_feature_senses_something():
    """D11: ``context.gated`` sets the schedule at feature 0 and leaves it neutral at feature 1."""
    base = context.default_params(16, dtype=jnp.float64)
    p = context.gated({"goal_gain": 0.5}, base, "m_motion")
    c = jnp.asarray(np.random.default_rng(3).random(len(context.FEATURES)))
    k = context.FEATURES.index("m_motion")
    at = lambda v: context.schedule(context.outputs(p, c.at[k].set(v)))
    np.testing.assert_allclose(float(at(0.0).goal_gain), 0.5, rtol=1e-5)
    assert float(at(1.0).goal_gain) == 1.0 and float(at(1.0).speed) == 1.0
    assert 0.5 < float(at(0.5).goal_gain) < 1.0
    with pytest.raises(ValueError, match="m_nosuch"):
        context.gated({"goal_gain": 0.5}, base, "m_nosuch")


@pytest.mark.parametrize("name", ["train_es", "train_es_constant", "train_es_affine", "train_es_motion", "train_es_motion_4096", "train_es_clean_end"])
def test_every_shipped_es_training_file_loads(name):
    from pathlib import Path

    from covg_jax import train_cli

    path = Path(es.__file__).resolve().parent.parent / "configs" / f"{name}.yaml"
    esc, dists, _ = train_cli.load_es_file(path)
    assert dists and esc.population % 2 == 0
    seeds = {esc.seed + 1000 * g + i for g in range(esc.generations) for i in range(len(dists))}
    assert not seeds & {esc.val_seed + i for i in range(len(dists))}  # training and validation scenes disjoint


def test_set_reaches_the_es_section_strictly():
    """``covg train FILE --set es.seed=...`` sets a field of the ``es`` section (a second seed from
    the shipped file); other keys go to the family configs; a bad es key or value is refused."""
    from pathlib import Path

    from covg_jax import train_cli
    from covg_jax.config import ConfigError

    path = Path(es.__file__).resolve().parent.parent / "configs" / "train_es_motion.yaml"
    esc, dists, raw = train_cli.load_es_file(path, ["es.seed=43000", "es.what=constant", "sim.steps=300"])
    assert esc.seed == 43000 and esc.what == "constant" and raw["es"]["seed"] == 43000
    assert all(d.cfg.sim.steps == 300 for d in dists)
    with pytest.raises(ConfigError, match="es.seeed"):
        train_cli.load_es_file(path, ["es.seeed=1"])
    with pytest.raises(ConfigError, match="es.what"):
        train_cli.load_es_file(path, ["es.what=everything"])


def test_fixed_ends_hold_the_lag_end_neutral_while_the_clean_end_learns(tmp_path, monkeypatch):
    """``fixed_ends: [m_motion]``: the goal gain's logit where m_motion = 0 stays at the start's
    (neutral) value through a run (never perturbed, never updated) while the clean end moves;
    the ES sees a fitness that would pull both ends, so only the mask keeps the held one."""
    from types import SimpleNamespace

    esc = build_dataclass(es.ESConfig, {"what": "affine", "schedules": ["goal_gain"], "features": ["m_motion"],
                                        "fixed_ends": ["m_motion"], "generations": 6, "population": 4, "scenes": 2,
                                        "lr": 0.3, "val_every": 100, "shaping": "centered"}, "es")
    base = ctl.init_params(CFG, jnp.float32)
    np.testing.assert_array_equal(es.learned_mask(esc, base), [1, 1, 1, 0])  # [o(c=1), a_r, a_s, o(m_motion=0)]
    for what in ("constant", "context", "affine"):  # nothing held without fixed_ends (context: rows are RBF centres)
        plain = es.ESConfig(what=what)
        np.testing.assert_array_equal(es.learned_mask(plain, base), np.ones(es.theta_size(plain, base)))
    j, f = context.SCHEDULES.index("goal_gain"), context.FEATURES.index("m_motion")

    def ends(p):
        c = jnp.ones(len(context.FEATURES), jnp.float32)
        return (float(context.outputs(p.context, c)[j]), float(context.outputs(p.context, c.at[f].set(0.0))[j]))

    seen = []

    def fake_rewards(esc_, b, p):
        o1, o0 = ends(p)
        seen.append(o0)
        r = np.full(2, -(o1 - 1.0) ** 2 - (o0 - 2.0) ** 2)  # pulls o(1) to 1 and, were it free, o(0) to 2
        return {"reward": r, "success": np.ones(2, bool), "scored": np.ones(2, bool), "spl": np.ones(2), "collision": np.zeros(2)}

    dist = es.Distribution("random", CFG)
    monkeypatch.setattr(es, "make_batch", lambda d, n, seed, steps=0, dtype=None: SimpleNamespace(dist=d, scored=np.ones(n, bool)))
    monkeypatch.setattr(es, "episode_rewards", fake_rewards)
    out = es.train_es([dist], esc, tmp_path / "run", base=base, progress=False)
    o1, o0 = ends(out["params"])
    assert o0 == 0.0 and set(seen) == {0.0}  # no member ever moved the held end
    assert o1 > 0.3  # the clean end learned towards 1
    with pytest.raises(ConfigError, match="es.fixed_ends"):
        build_dataclass(es.ESConfig, {"what": "affine", "features": ["m_motion"], "fixed_ends": ["m_goal"]}, "es")
    with pytest.raises(ConfigError, match="es.fixed_ends"):
        build_dataclass(es.ESConfig, {"what": "constant", "fixed_ends": ["m_motion"]}, "es")
