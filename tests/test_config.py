"""Strict config loading: every kind of bad value names its dotted path and value."""

import subprocess
import sys

import pytest
import yaml

from covg_jax.config import ConfigError, builtin_config_path, config_from_dict, config_to_dict, load_config, replace, resolve_config


def base():
    return yaml.safe_load(builtin_config_path("paper_sim").read_text())


def set_path(d, dotted, value):
    node = d
    *head, last = dotted.split(".")
    for p in head:
        node = node[int(p)] if p.isdigit() else node[p]
    node[last] = value
    return d


def test_shipped_configs_load_with_paper_values():
    sim = resolve_config("paper_sim")
    assert sim.controller.horizon == 10
    assert sim.controller.q_track == (1.2,) * 8
    assert sim.controller.q_theta == 0.8
    assert sim.controller.r == (0.1, 0.1, 0.05, 0.05)
    assert sim.scene.target_points == ((6.0, 6.0, 4.0, 4.0), (6.0, 4.0, 6.0, 4.0), (2.0, 2.0, 1.0, 1.0))
    hw = resolve_config("hardware")
    assert hw.sim.dt == 0.02 and hw.controller.horizon == 8
    assert hw.controller.q_track == (1.5,) * 8 and hw.controller.q_theta == 1.0
    assert hw.controller.r == (0.1, 0.15, 0.05, 0.05) and hw.controller.s == (0.05,) * 4
    v = hw.controller.vicg
    assert (v.s_v, v.k_a, v.k_vicg) == (1.5, 0.5, 1.2)
    assert (hw.controller.adp.gamma, hw.controller.adp.alpha_td) == (0.98, 0.01)
    assert hw.robot.safety_buffer == 0.3


def test_round_trip_and_hashable():
    cfg = resolve_config("paper_sim")
    assert config_from_dict(config_to_dict(cfg)) == cfg
    hash(cfg)  # usable as a static jit argument


@pytest.mark.parametrize(
    "path, value, reason",
    [
        ("camera.fx", 0.0, "must be >"),
        ("camera.fx", -3.0, "must be >"),
        ("camera.fx", "400", "expected a number"),
        ("camera.width", 640.5, "expected an integer"),
        ("controller.horizon", 0, "must be >="),
        ("robot.radius", -0.1, "must be >"),
        ("scene.obstacles.6.radius", -0.2, "must be >="),
        ("robot.v_min", 2.0, "v_min > v_max"),
        ("controller.depth.z_min", 30.0, "z_min > z_max"),
        ("controller.q_track", [1.0, 1.0], "expected 8 items"),
        ("camera.interaction", "average", "must be one of"),
        ("controller.adp.enabled", "yes", "expected true or false"),
        ("scene.random.radius_min", 2.0, "radius_min > radius_max"),
        ("scene.obstacles.0.kind", "blob", "must be one of"),
    ],
)
def test_bad_values_name_path_and_value(path, value, reason):
    d = set_path(base(), path, value)
    with pytest.raises(ConfigError) as ei:
        config_from_dict(d)
    err = ei.value
    shown = path.replace(".6.", "[6].").replace(".0.", "[0].")
    assert shown in str(err) or path.split(".")[-1] in err.path, str(err)
    assert reason in str(err)
    assert repr(value) in str(err) or isinstance(value, list) or "v_min" in path or "z_min" in path


def test_unknown_key():
    d = base()
    d["controller"]["horizn"] = 10
    with pytest.raises(ConfigError, match=r"controller\.horizn: unknown key"):
        config_from_dict(d)


def test_missing_required_value():
    d = base()
    del d["camera"]["fx"]
    with pytest.raises(ConfigError, match=r"camera\.fx: missing required value"):
        config_from_dict(d)


def test_non_convex_polygon_rejected():
    d = base()
    d["scene"]["obstacles"].append({"kind": "polygon", "vertices": [[0, 0], [2, 0], [1, 0.3], [2, 2], [0, 2]]})
    with pytest.raises(ConfigError, match=r"scene\.obstacles\[7\]\.vertices: polygon must be convex"):
        config_from_dict(d)


def test_bad_files(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("camera: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "list.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="YAML mapping"):
        load_config(tmp_path / "list.yaml")


def test_nan_in_config_rejected():
    d = set_path(base(), "camera.fy", float("nan"))
    with pytest.raises(ConfigError, match=r"camera\.fy: expected a finite number"):
        config_from_dict(d)


def test_replace_validates():
    cfg = resolve_config("paper_sim")
    assert replace(cfg, **{"sim.steps": 5}).sim.steps == 5
    with pytest.raises(ConfigError, match=r"sim\.steps"):
        replace(cfg, **{"sim.steps": 0})


def test_cli_check_config(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "covg_jax.cli", "check-config", "paper_sim"], capture_output=True, text=True)
    assert ok.returncode == 0 and ok.stdout == "paper_sim: valid\n"
    shown = subprocess.run([sys.executable, "-m", "covg_jax.cli", "check-config", "paper_sim", "--print"], capture_output=True, text=True)
    assert shown.returncode == 0 and "horizon: 10" in shown.stdout
    d = set_path(base(), "lidar.num_beams", 0)
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(d))
    bad = subprocess.run([sys.executable, "-m", "covg_jax.cli", "check-config", str(f)], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "lidar.num_beams" in bad.stderr and "got 0" in bad.stderr
