"""The `covg` command: show-scene writes a picture of the configured and of a random scene."""

from covg_jax import cli


def test_show_scene_configured_and_random(tmp_path, capsys):
    out = tmp_path / "scene.png"
    assert cli.main(["show-scene", "paper_sim", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000 and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out2 = tmp_path / "random.png"
    assert cli.main(["show-scene", "hardware", "--seed", "3", "--out", str(out2)]) == 0
    assert out2.stat().st_size > 10_000
    assert "wrote" in capsys.readouterr().out


def test_unknown_builtin_config_is_a_config_error(capsys):
    assert cli.main(["check-config", "no_such_config"]) == 2
    assert "no such built-in config" in capsys.readouterr().err
