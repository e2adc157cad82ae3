"""The ``covg`` command.

    covg check-config FILE            validate a config and print it resolved (YAML)
    covg show-scene CONFIG [--seed S] [--out FILE.png]
                                      draw a scene: the configured one, or a random draw with --seed

CONFIG is a path to a YAML file or the name of a built-in config (``paper_sim``, ``hardware``).
Exit status: 0 on success, 2 on a config error (the message names the dotted path and the value).
"""

from __future__ import annotations

import argparse
import sys

import yaml

from .config import ConfigError, config_to_dict, resolve_config


def _cmd_check_config(args) -> int:
    cfg = resolve_config(args.config)
    print(f"# {args.config}: valid")
    print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None), end="")
    return 0


def _cmd_show_scene(args) -> int:
    import jax

    from . import plots
    from .scene import scene_from_config

    cfg = resolve_config(args.config)
    if args.seed is None:
        scene = scene_from_config(cfg)
        title = f"{args.config}: configured scene"
    else:
        from .scene_sampler import sample_scene

        scene = sample_scene(jax.random.PRNGKey(args.seed), cfg)
        title = f"{args.config}: random scene, seed {args.seed}" + ("" if bool(scene.valid) else " (REJECTED draw)")
    out = plots.show_scene(cfg, scene, args.out, title=title)
    print(f"wrote {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="covg", description="CoVG-MPC visual servoing in JAX")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check-config", help="validate a config file and print it resolved")
    c.add_argument("config")
    c.set_defaults(func=_cmd_check_config)

    s = sub.add_parser("show-scene", help="draw a scene: top-down map beside the camera image")
    s.add_argument("config", nargs="?", default="paper_sim")
    s.add_argument("--seed", type=int, default=None, help="draw a random scene from the config's generator")
    s.add_argument("--out", default="scene.png")
    s.set_defaults(func=_cmd_show_scene)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
