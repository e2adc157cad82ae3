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


def test_every_cli_argument_has_a_help_line():
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = [f"covg {name} {act.dest}" for name, p in sub.choices.items() for act in p._actions
               if not isinstance(act, argparse._HelpAction) and not act.help]
    assert not missing, missing
    assert {"sweep", "run", "replay", "bag-info", "train", "export", "check-config", "robustness", "reproduce"} <= set(sub.choices)
