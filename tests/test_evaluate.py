"""``covg evaluate`` (covg_jax/studies/evaluate.py, docs/evaluate.md): the CLI's arguments, the
strict family files, the paired statistics and one tiny end-to-end run."""

import json
import math

import numpy as np
import pytest

from covg_jax import cli
from covg_jax.config import ConfigError, NominalFaultsConfig
from covg_jax.studies import evaluate as ev

FLAGS = ("--suite", "--families", "--methods", "--reference", "--scenes", "--seed-offset", "--out", "--float64", "--no-progress")


def _evaluate_parser():
    p = cli.build_parser()
    sub = next(a for a in p._actions if a.__class__.__name__ == "_SubParsersAction")
    return sub.choices["evaluate"]


def test_help_lists_and_documents_every_argument(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["evaluate", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for flag in FLAGS:
        assert flag in text
    for action in _evaluate_parser()._actions:
        assert action.help and action.help.strip(), f"{action.option_strings} has no help"


def test_shipped_suite_and_families():
    suite = ev.load_suite("suite")
    names = [f.name for f in suite.families]
    assert names == ["paper", "random", "dense", "realistic", "stress", "hardware"]
    seeds = [f.seed for f in suite.families]
    assert len(set(seeds)) == len(seeds) and not set(seeds) & set(ev.RESERVED_SEEDS)
    cfg = {f.name: ev.family_config(f) for f in suite.families}
    # dense: more obstacles, packed closer to the route than random
    d, r = cfg["dense"].scene.random, cfg["random"].scene.random
    assert d.num_obstacles_min > r.num_obstacles_max and d.lateral_spread < r.lateral_spread
    # realistic sensors
    rs = cfg["realistic"]
    assert (rs.sim.pixel_noise_std, rs.lidar.range_noise_std, rs.faults.actuator_delay_steps) == (1.0, 0.01, 1.0)
    assert (rs.faults.actuator_gain_error, rs.faults.intrinsics_error) == (0.1, 0.03)
    # stress: every fault at the robustness study's level 1 (the latency in seconds: the study runs at 10 Hz)
    st, nom = cfg["stress"], NominalFaultsConfig()
    for f in ev.flt.KINDS["combined"]:
        if f == "actuator_delay_steps":
            assert math.isclose(st.faults.actuator_delay_steps * st.sim.dt, nom.actuator_delay_steps * 0.1)
        else:
            assert getattr(st.faults, f) == getattr(nom, f), f
    assert cfg["hardware"].sim.dt == 0.02 and not cfg["hardware"].sim.end_on_success
    assert [f.scene_set for f in suite.families] == ["fixed", "random", "random", "random", "random", "fixed"]


def _family(tmp_path, text, name="fam.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = "name: tiny\nbase: paper_sim\nscene_set: fixed\nseed: 7101\nscenes: 2\n"


@pytest.mark.parametrize("extra, path, value", [
    ("sceens: 4\n", "sceens", 4),                                         # unknown key
    ("overrides: {sim.stepz: 20}\n", "overrides.sim.stepz", 20),           # unknown override key
    ("overrides: {faults.pixel_noise_std: -1.0}\n", "overrides.faults.pixel_noise_std", -1.0),  # bad override value
    ("overrides: {sim: {steps: 3}}\n", "overrides.sim", {"steps": 3}),  # a whole section would reset its other fields
])
def test_bad_family_key_or_value_is_one_line_error(tmp_path, extra, path, value):
    p = _family(tmp_path, GOOD + extra)
    with pytest.raises(ConfigError) as e:
        ev.load_family(p)
    assert e.value.path == path and e.value.value == value
    msg = str(e.value)
    assert "\n" not in msg and path in msg and repr(value) in msg


@pytest.mark.parametrize("old, new, path", [
    ("scene_set: fixed", "scene_set: grid", "scene_set"),
    ("seed: 7101", "seed: 1001", "seed"),          # a training seed is not held out
    ("scenes: 2", "scenes: 0", "scenes"),
    ("base: paper_sim", "base: no_such_config", "base"),
])
def test_bad_family_values_are_refused(tmp_path, old, new, path):
    with pytest.raises(ConfigError) as e:
        ev.load_family(_family(tmp_path, GOOD.replace(old, new)))
    assert e.value.path == path and "\n" not in str(e.value)


def test_cli_refuses_a_bad_family_in_one_line(tmp_path, capsys):
    _family(tmp_path, GOOD + "overrides: {sim.steps: 0}\n")
    (tmp_path / "suite.yaml").write_text("families: [fam]\nmethods: [ibvs]\nreference: ibvs\n")
    assert cli.main(["evaluate", "--suite", str(tmp_path / "suite.yaml"), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "overrides.sim.steps" in err and "(got 0)" in err
    _family(tmp_path, GOOD)
    assert cli.main(["evaluate", "--suite", str(tmp_path / "suite.yaml"), "--methods", "ibvs@checkpoints/paper_sim"]) == 2
    assert "no learnable parameters" in capsys.readouterr().err
    assert cli.main(["evaluate", "--suite", str(tmp_path / "suite.yaml"), "--methods", "nope"]) == 2
    assert "unknown controller" in capsys.readouterr().err


def test_method_specs():
    m = ev.parse_method("mine=covg_mpc@checkpoints/paper_sim")
    assert (m.label, m.name, m.bundle) == ("mine", "covg_mpc", "checkpoints/paper_sim")
    assert ev.parse_method("covg_mpc").bundle is None and ev.parse_method("covg_mpc@untrained").bundle is None
    assert ev.parse_method("oracle").label == "oracle (privileged)"
    with pytest.raises(ConfigError):
        ev.parse_method("mppi@checkpoints/paper_sim")


def test_paired_proportion_hand_computed():
    # 10 scenes: both succeed 5, only a 3, only b 1, neither 1
    a = np.array([1, 1, 1, 1, 1, 1, 1, 1, 0, 0], bool)
    b = np.array([1, 1, 1, 1, 1, 0, 0, 0, 1, 0], bool)
    r = ev.paired(a, b)
    # by hand (Newcombe 1998, method 10): p1 = 0.8, p2 = 0.6; Wilson 95% (z = 1.96): 8/10 -> [0.49016, 0.94332],
    # 6/10 -> [0.31267, 0.83182]; phi = (5*1 - 3*1) / sqrt(8*2*6*4) = 2 / sqrt(384) = 0.10206;
    # lo = 0.2 - sqrt(0.30984^2 - 2 phi 0.30984 0.23182 + 0.23182^2) = 0.2 - 0.36754 = -0.16754
    # hi = 0.2 + sqrt(0.14332^2 - 2 phi 0.14332 0.28733 + 0.28733^2) = 0.2 + 0.30772 = 0.50772
    assert math.isclose(r["diff"], 0.2, abs_tol=1e-12)
    assert (r["a_only"], r["b_only"], r["n"]) == (3, 1, 10)
    np.testing.assert_allclose(r["ci95"], [-0.16754, 0.50772], atol=2e-5)
    same = ev.paired(a, a)
    assert same["diff"] == 0.0 and same["ci95"][0] < 0 < same["ci95"][1]


def test_paired_bootstrap():
    a = np.array([1.0, 2.0, 3.0, 4.0, np.nan])
    b = np.array([0.5, 1.5, 2.5, 3.5, 1.0])
    r = ev.paired(a, b)  # a constant shift: every resample gives it; the NaN pair is left out
    assert r["n"] == 4 and r["diff"] == pytest.approx(0.5) and r["ci95"] == pytest.approx([0.5, 0.5])
    x = np.arange(20.0)
    r1, r2 = ev.paired(x, np.zeros(20)), ev.paired(x, np.zeros(20))
    assert r1 == r2 and r1["ci95"][0] < 9.5 < r1["ci95"][1]  # fixed seed: reproducible
    assert ev.paired(x, np.zeros(20), "median")["diff"] == 9.5


def test_tiny_end_to_end(tmp_path, capsys):
    # one family (the paper scene, jittered), two method specs of one controller (one compile):
    # pairing makes their rows identical, scene by scene
    _family(tmp_path, GOOD + "overrides: {sim.steps: 20, lidar.num_beams: 31, sim.batching: vmap}\n")
    (tmp_path / "suite.yaml").write_text("families: [fam]\nmethods: [ibvs]\nreference: ibvs\n")
    out = tmp_path / "out"
    rc = cli.main(["evaluate", "--suite", str(tmp_path / "suite.yaml"), "--methods", "ibvs,twin=ibvs", "--reference", "ibvs",
                   "--scenes", "2", "--out", str(out), "--no-progress"])
    assert rc == 0
    printed = capsys.readouterr().out  # the overview table and where the files are, not the whole report
    assert "## Overview" in printed and "## tiny" not in printed and f"wrote {out}: evaluate.md" in printed
    for f in ("evaluate.md", "evaluate.json", "evaluate.png", "per_scene.csv"):
        assert (out / f).stat().st_size > 0
    summary = json.loads((out / "evaluate.json").read_text())
    fam = summary["families"]["tiny"]
    assert fam["scenes"] == 2 and fam["seed"] == 7101 and fam["steps"] == 20
    twin = fam["methods"]["twin"]
    assert twin["vs_reference"]["success"]["diff"] == 0.0 and twin["vs_reference"]["final_error_px"]["diff"] == 0.0
    assert twin["vs_reference"]["min_clearance_m"]["diff"] == 0.0 and twin["min_clearance_m_median"] > 0  # no collision in 20 steps
    assert set(fam["methods"]) == {"IBVS (Z*)", "twin"}
    rows = (out / "per_scene.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2
    strip = lambda r: r.split(",", 3)[3]  # noqa: E731 (family, method, spec cut off)
    assert strip(rows[1]) == strip(rows[3]) and strip(rows[2]) == strip(rows[4])
    back = ev.read_per_scene(out / "per_scene.csv")["tiny"]  # read back as written (experiments/pair_evaluations.py)
    assert set(back) == {"IBVS (Z*)", "twin"} and back["twin"]["valid"].dtype == bool and back["twin"]["steps"].dtype.kind == "i"
    again = ev.method_summary(back["twin"], back["IBVS (Z*)"], back["twin"]["valid"])
    assert again["success"] == twin["success"] and again["reasons"] == twin["reasons"] and again["scenes"] == twin["scenes"]
    md = (out / "evaluate.md").read_text()
    assert "## tiny" in md and "(reference)" in md and "evaluate.png" in md
    assert "Δ min clearance m (median) [95% CI]" in md and "+0.000 [+0.000, +0.000]" in md
    ev.render(out)  # the report re-rendered from evaluate.json is the same
    assert (out / "evaluate.md").read_text() == md


def test_the_figure_draws_an_interval_that_misses_its_estimate_by_round_off(tmp_path):
    """A Wilson or bootstrap interval of all-equal values can end 1 ulp inside its estimate;
    matplotlib refuses negative error bars, and that lost a finished evaluation's report."""
    one = 1.0 - 2.0 ** -52
    m = {"success": {"rate": 1.0, "ci95": [0.93, one]}, "spl": {"mean": 0.5, "ci95": [0.5 + 1e-17, 0.5]}}
    summary = {"settings": {"suite": "t", "methods": [{"label": "a"}, {"label": "b"}]},
               "families": {"f": {"valid_scenes": 4, "methods": {"a": m, "b": m}}}}
    path = ev.figure(summary, tmp_path / "e.png")
    assert path.exists() and path.stat().st_size > 1000
