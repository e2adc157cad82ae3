"""The ``covg`` command.

    covg check-config FILE [--print]  validate a config (one line; --print: and print it resolved, YAML)
    covg show-scene CONFIG [--seed S] [--out FILE.png]
                                      draw a scene: the configured one, or a random draw with --seed
    covg sweep CONFIG [--scenes N] [--seed S] [--controller NAME] [--out DIR] [--fixed-scene]
                                      closed-loop episodes over many scenes: per_scene.csv,
                                      summary.json and figures in DIR
    covg run CONFIG [--out DIR] [--controller NAME] [--seed S]
                                      one episode of the configured scene and the paper's figure kinds
    covg run CONFIG --bag DIR         ... and the episode as a ROS 2 bag (rosbag2, MCAP; docs/bags.md)
    covg replay BAG [--bundle DIR] [--out DIR] [--topic ROLE=NAME]
                                      a recorded bag through the online controller: commands, statuses,
                                      latency and error plots in DIR
    covg bag-info BAG                 topics, types and message counts of a bag
    covg robustness CONFIG [--out DIR] [--scenes N] [--methods A,B] [--kinds K,L] [--levels 0,1,2]
                                      success / collision versus fault level (docs/robustness.md)
    covg evaluate [--suite FILE|NAME] [--families A,B] [--methods SPEC,SPEC] [--reference SPEC] [--scenes N]
                  [--seed-offset K] [--out DIR] [--float64]
                                      paired comparison of methods and bundles on the shipped scene
                                      families (docs/evaluate.md)

CONFIG is a path to a YAML file or the name of a built-in config (``paper_sim``, ``hardware``).
Exit status: 0 on success, 2 on a config error (the message names the dotted path and the value).
"""

from __future__ import annotations

import argparse
import json
import sys

import yaml

from covg_jax import distributed as dist
from covg_jax import cache
from covg_jax.config import ConfigError, add_set_argument, apply_sets, config_to_dict, resolve_config


def _config(args):
    """The command's config: ``args.config`` resolved, its ``--set KEY=VALUE`` options applied (strict)."""
    return apply_sets(resolve_config(args.config), getattr(args, "set", None))


def _cmd_check_config(args) -> int:
    cfg = _config(args)
    name = args.config + (f" with --set {', '.join(args.set)}" if args.set else "")
    if args.print:
        print(f"# {name}: valid")
        print(yaml.safe_dump(config_to_dict(cfg), sort_keys=False, default_flow_style=None), end="")
    else:
        print(f"{name}: valid")
    return 0


def _cmd_show_scene(args) -> int:
    import jax

    from covg_jax.sim import plots
    from covg_jax.model.scene import scene_from_config

    cfg = _config(args)
    if args.seed is None:
        scene = scene_from_config(cfg)
        title = f"{args.config}: configured scene"
    else:
        from covg_jax.sim.scene_sampler import sample_scene

        # one program (op by op the sampler compiled ~300 small ones: most of the command's time)
        scene = jax.jit(sample_scene, static_argnums=(1,))(jax.random.PRNGKey(args.seed), cfg)
        title = f"{args.config}: random scene, seed {args.seed}" + ("" if bool(scene.valid) else " (REJECTED draw)")
    out = plots.show_scene(cfg, scene, args.out, title=title)
    print(f"wrote {out}")
    return 0


def _dtype(args):
    import jax
    import jax.numpy as jnp

    if args.float64:
        jax.config.update("jax_enable_x64", True)
        return jnp.float64
    return jnp.float32


def _cmd_sweep(args) -> int:
    cfg = _config(args)
    if args.scenes < 1:
        raise ConfigError("--scenes", args.scenes, "must be >= 1")
    dist.join(args)  # before anything touches the XLA backend (module-level constants do, on import)
    from covg_jax.control import controllers
    from covg_jax.sim import sweep
    from covg_jax.config import replace

    if args.bag_episodes < 0:
        raise ConfigError("--bag-episodes", args.bag_episodes, "must be >= 0")
    if args.steps is not None:
        cfg = replace(cfg, **{"sim.steps": args.steps})
    controllers.configure(cfg, args.controller)  # unknown names fail here, before any compilation
    dtype = _dtype(args)
    summary = sweep.run_sweep(
        cfg, scenes=args.scenes, seed=args.seed, out_dir=args.out, controller=args.controller, fixed=args.fixed_scene, dtype=dtype,
        progress=not args.no_progress, plot_episodes=args.plot_episodes, params="untrained" if args.untrained else None,
        bag_episodes=args.bag_episodes,
    )

    if not dist.is_writer():
        import jax

        print(f"process {jax.process_index()}: done (process 0 writes {args.out})")
        return 0
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    from covg_jax.sim import terminal

    print(terminal.sweep_table(summary, args.out, args.config))
    return 0


def _cmd_run(args) -> int:
    import jax

    from covg_jax.control import controllers
    from covg_jax.sim import plots, episode as sim
    from covg_jax.model.scene import scene_from_config

    cfg = controllers.configure(_config(args), args.controller)
    if args.steps is not None:
        from covg_jax.config import replace

        cfg = replace(cfg, **{"sim.steps": args.steps})
    dtype = _dtype(args)
    scene = scene_from_config(cfg, dtype)
    from covg_jax.sim.sweep import resolve_params

    params, source = resolve_params(cfg, "untrained" if args.untrained else None, dtype)
    key = jax.random.PRNGKey(args.seed)
    traj, m = sim.rollout(cfg, params, scene, key)
    paths = plots.run_figures(cfg, scene, traj, args.out)
    if args.bag:
        from pathlib import Path

        from covg_jax import bag

        obs = sim.episode_observations(cfg, scene, key, traj)
        dest = Path(args.bag)
        bag.write_episode_bag(dest, cfg, scene, traj, obs, {"seed": args.seed})  # replaced in one rename
        paths.append(dest)
    outcome = sim.REASONS[int(m.reason)]
    result = {
        "controller": cfg.controller.name, "params": source, "outcome": outcome, "steps": int(m.steps),
        "final_error_px": float(m.final_error_px), "rmse_px": float(m.rmse_px),
        "min_clearance_m": float(m.min_clearance_m), "path_length_m": float(m.path_length_m),
        "goal_distance_m": float(m.goal_distance_m), "reached_goal_region": bool(m.reached_goal),
        "qp_failures": int(m.qp_failures), "fov_violation_steps": int(m.fov_violation_steps),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    from covg_jax.sim import terminal

    print(terminal.run_table(result, paths))
    return 0


def _cmd_replay(args) -> int:
    from pathlib import Path

    from covg_jax import bag
    from covg_jax.deploy import replay as replay_mod
    from covg_jax.bundle import BundleError
    from covg_jax.deploy.online import OnlineController

    try:
        topics = bag.parse_topics(args.topic)
        data = bag.read_bag(args.bag, topics)
        if data.truncated:
            print(f"warning: bag {args.bag} is cut short: {data.truncated}; replaying up to the cut", file=sys.stderr)
        oc = OnlineController.load(args.bundle, use_function=args.use_function, dtype=args.dtype)
    except (bag.BagError, BundleError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from tqdm import tqdm

    bar = None if args.no_progress else tqdm(unit="tick", desc="replay")

    def tick(k, n):
        if bar is not None:
            bar.total = n
            bar.update(k - bar.n)

    try:
        res = replay_mod.replay(data, oc, progress=tick)
    finally:
        if bar is not None:
            bar.close()
    out = Path(args.out or f"out/replay_{Path(args.bag).name}")
    summary = replay_mod.write_replay(out, data, res, oc)
    print(json.dumps(summary, indent=2))
    print(f"wrote {out}: commands.csv, commands_bag/, replay.json, error.png, commands.png")
    return 0


def _cmd_bag_info(args) -> int:
    from covg_jax import bag

    try:
        print(json.dumps(bag.bag_info(args.bag), indent=2))
    except bag.BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


def _cmd_reproduce(args) -> int:
    from pathlib import Path

    if args.target == "paper-a":
        from covg_jax.studies import reproduce

        if args.scenes < 1 or args.hw_reps < 1:
            raise ConfigError("--scenes/--hw-reps", (args.scenes, args.hw_reps), "must be >= 1")
        out = Path(args.out or "out/paper_a")
        summary = reproduce.reproduce_paper_a(
            out, scenes=args.scenes, hw_reps=args.hw_reps, random_full_rate=args.random_full, progress=not args.no_progress,
            sim_steps=args.steps, hw_steps=args.steps, random_steps=args.steps, trained=not args.untrained,
        )
        print((out / "report.md").read_text())
        print(json.dumps(summary["timings"]))
        return 0
    from covg_jax.nmpc import cli as nmpc_cli

    out = Path(args.out or "out/paper_b")
    summary = nmpc_cli.reproduce(out, quick=args.quick, runs=args.runs)
    print(json.dumps(summary, indent=2, default=str))
    return 0


def _cmd_robustness(args) -> int:
    from covg_jax.config import replace

    cfg = _config(args)
    over: dict = {}
    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]  # noqa: E731
    if args.scenes is not None:
        over["robustness.scenes"] = args.scenes
    if args.steps is not None:
        over["robustness.steps"] = args.steps
    if args.methods is not None:
        over["robustness.methods"] = split(args.methods)
    if args.kinds is not None:
        over["robustness.kinds"] = split(args.kinds)
    if args.levels is not None:
        try:
            over["robustness.levels"] = [float(x) for x in split(args.levels)]
        except ValueError:
            raise ConfigError("--levels", args.levels, "expected comma-separated numbers") from None
    if args.seed is not None:
        over["robustness.seed"] = args.seed
    if args.scene_set is not None:
        over["robustness.scene_set"] = args.scene_set
    if args.full_rate:
        over["robustness.reduced_rate"] = False
    if over:
        cfg = replace(cfg, **over)  # validated: errors name robustness.<field>
    dist.join(args)  # before anything touches the XLA backend
    from covg_jax.studies import robustness

    summary = robustness.run_robustness(cfg, args.out, progress=not args.no_progress)
    if not dist.is_writer():
        return 0
    from pathlib import Path

    from covg_jax.sim import terminal

    report = Path(args.out) / "report.md"
    table = terminal.markdown_section(report.read_text(), "Summary") if report.exists() else None
    if table:
        print(table)
    print(f"wrote {args.out}: report.md, results.json/csv, per_episode.csv, tables and figures "
          f"({summary['timing']['total_s']:.0f} s)")
    return 0


def _cmd_evaluate(args) -> int:
    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]  # noqa: E731
    from covg_jax.studies import evaluate as ev

    suite = ev.load_suite(args.suite)  # config errors before any compilation
    families = split(args.families) if args.families is not None else None
    methods = split(args.methods) if args.methods is not None else None
    if families is not None and not families:
        raise ConfigError("--families", args.families, "expected comma-separated family names")
    if methods is not None and not methods:
        raise ConfigError("--methods", args.methods, "expected comma-separated method specs")
    for i, m in enumerate(methods or ()):
        ev.parse_method(m, f"--methods[{i}]")
    if args.reference is not None:
        ev.parse_method(args.reference, "--reference")
    for f in families or ():
        if f not in [x.name for x in suite.families]:
            ev.load_family(f)  # a family file outside the suite; unknown names fail here
    if args.scenes is not None and args.scenes < 1:
        raise ConfigError("--scenes", args.scenes, "must be >= 1")
    from covg_jax.config import parse_sets

    sets = parse_sets(args.set)
    dtype = _dtype(args)
    summary = ev.evaluate(suite, methods, args.reference, args.scenes, args.out, args.seed_offset, families, dtype,
                          progress=not args.no_progress, sets=sets)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
        return 0
    from covg_jax.sim import terminal

    md = (__import__("pathlib").Path(args.out) / "evaluate.md").read_text()
    print(terminal.markdown_section(md, "Overview") or md)
    print(f"wrote {args.out}: evaluate.md (per family: intervals, time to success, collisions, final error, clearance, failure reasons), "
          f"evaluate.json, evaluate.png, per_scene.csv ({summary['timing']['total_s']:.0f} s)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="covg", description="CoVG-MPC visual servoing in JAX")
    sub = p.add_subparsers(dest="command", required=True)

    c = sub.add_parser("check-config", help="validate a config file (one line; --print shows it resolved)")
    c.add_argument("config", help="a YAML path or a built-in config name (paper_sim, hardware)")
    c.add_argument("--print", action="store_true", help="also print the resolved config as YAML")
    add_set_argument(c)
    c.set_defaults(func=_cmd_check_config)

    s = sub.add_parser("show-scene", help="draw a scene: top-down map beside the camera image")
    s.add_argument("config", nargs="?", default="paper_sim", help="a YAML path or a built-in config name (default paper_sim)")
    s.add_argument("--seed", type=int, default=None, help="draw a random scene from the config's generator")
    s.add_argument("--out", default="scene.png", help="PNG file to write (default scene.png)")
    add_set_argument(s)
    s.set_defaults(func=_cmd_show_scene)

    from covg_jax.control.controllers import NAMES

    w = sub.add_parser("sweep", help="closed-loop episodes over many scenes")
    w.add_argument("config", nargs="?", default="paper_sim", help="a YAML path or a built-in config name (default paper_sim)")
    w.add_argument("--scenes", type=int, default=64, help="number of episodes (default 64)")
    w.add_argument("--seed", type=int, default=0, help="seed of the scenes and noise; the same seed gives the same sweep (default 0)")
    w.add_argument("--controller", default=None, help=f"one of {', '.join(NAMES)} (default: controller.name of the config)")
    w.add_argument("--steps", type=int, default=None, help="override sim.steps")
    w.add_argument("--out", default="out/sweep", help="output folder, replaced atomically (default out/sweep)")
    w.add_argument("--fixed-scene", action="store_true", help="the configured scene with jittered start poses, not random scenes")
    w.add_argument("--float64", action="store_true", help="run in float64 (default float32)")
    w.add_argument("--plot-episodes", type=int, default=8, help="episodes re-run with trajectories for the figures")
    w.add_argument("--untrained", action="store_true", help="the untrained default parameters, not the committed trained bundle")
    w.add_argument("--bag-episodes", type=int, default=0, metavar="N",
                   help="also write the first N episodes as ROS 2 bags in OUT/bags/ (docs/bags.md)")
    w.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_argument(w)
    w.add_argument("--json", action="store_true", help="print the whole summary.json, not the table")
    dist.add_arguments(w)
    w.set_defaults(func=_cmd_sweep)

    r = sub.add_parser("run", help="one episode of the configured scene, with figures")
    r.add_argument("config", nargs="?", default="paper_sim", help="a YAML path or a built-in config name (default paper_sim)")
    r.add_argument("--controller", default=None, help=f"one of {', '.join(NAMES)}")
    r.add_argument("--steps", type=int, default=None, help="override sim.steps")
    r.add_argument("--seed", type=int, default=0, help="seed of the episode's noise (default 0)")
    r.add_argument("--out", default="out/run", help="folder for the figures (default out/run)")
    r.add_argument("--float64", action="store_true", help="run in float64 (default float32)")
    r.add_argument("--untrained", action="store_true", help="the untrained default parameters, not the committed trained bundle")
    r.add_argument("--bag", default=None, metavar="DIR", help="also write the episode as a ROS 2 bag (rosbag2, MCAP storage) at DIR")
    add_set_argument(r)
    r.add_argument("--json", action="store_true", help="print the episode's figures as JSON, not the table")
    r.set_defaults(func=_cmd_run)

    from pathlib import Path as _Path

    rp = sub.add_parser("replay", help="feed a recorded ROS 2 bag through the online controller (docs/bags.md)")
    rp.add_argument("bag", help="a rosbag2 folder (MCAP storage) or one .mcap file")
    rp.add_argument("--bundle", default=str(_Path(__file__).resolve().parent.parent / "checkpoints" / "paper_sim"),
                    help="the parameter bundle to run (default: the committed checkpoints/paper_sim)")
    rp.add_argument("--out", default=None, help="output folder (default out/replay_<bag name>)")
    rp.add_argument("--topic", action="append", default=[], metavar="ROLE=NAME",
                    help="topic of a role (features, scan, joints, odom, cmd_vel, gimbal_cmd, status); repeatable")
    rp.add_argument("--dtype", default=None, choices=("float32", "float64"), help="controller precision (default: the bundle's)")
    rp.add_argument("--use-function", action="store_true", help="run the bundle's serialized jax.export step")
    rp.add_argument("--no-progress", action="store_true", help="no progress bar")
    rp.set_defaults(func=_cmd_replay)

    bi = sub.add_parser("bag-info", help="topics, types and message counts of a ROS 2 bag")
    bi.add_argument("bag", help="a rosbag2 folder")
    bi.set_defaults(func=_cmd_bag_info)

    q = sub.add_parser("reproduce", help="regenerate a paper's tables and figures (paper-a: CoVG-MPC; paper-b: IBVS-NMPC)")
    q.add_argument("target", choices=("paper-a", "paper-b"), help="paper-a (CoVG-MPC, section IV) or paper-b (IBVS-NMPC)")
    q.add_argument("--out", default=None, help="output folder (default out/paper_a or out/paper_b)")
    q.add_argument("--scenes", type=int, default=1000, help="paper-a: random scenes of the randomized comparison")
    q.add_argument("--hw-reps", type=int, default=100, help="paper-a: repetitions of the hardware-style run")
    q.add_argument("--random-full", action="store_true", help="paper-a: randomized comparison at the full 20 Hz, H = 10 (hours)")
    q.add_argument("--steps", type=int, default=None, help="paper-a: override every episode length (smoke runs)")
    q.add_argument("--untrained", action="store_true",
                   help="paper-a: every method with the untrained defaults (default: the committed bundle where its config matches, as covg sweep)")
    q.add_argument("--quick", action="store_true", help="paper-b: a small smoke run")
    q.add_argument("--runs", type=int, default=None, help="paper-b: Monte-Carlo runs per disturbance level (default: the config's)")
    q.add_argument("--no-progress", action="store_true", help="no progress bars")
    q.set_defaults(func=_cmd_reproduce)

    b = sub.add_parser("robustness", help="success and collision rate versus fault level (docs/robustness.md)")
    b.add_argument("config", nargs="?", default="paper_sim", help="a YAML path or a built-in config name (default paper_sim)")
    b.add_argument("--out", default="out/robustness", help="output folder (default out/robustness)")
    b.add_argument("--scenes", type=int, default=None, help="scenes per (fault kind, level) cell (robustness.scenes)")
    b.add_argument("--steps", type=int, default=None, help="episode length in steps (robustness.steps)")
    b.add_argument("--methods", default=None, help="comma-separated controllers (robustness.methods)")
    b.add_argument("--kinds", default=None, help="comma-separated fault kinds (robustness.kinds)")
    b.add_argument("--levels", default=None, help="comma-separated multiples of the nominal magnitudes (robustness.levels)")
    b.add_argument("--seed", type=int, default=None, help="seed of the scenes (robustness.seed)")
    b.add_argument("--scene-set", choices=("random", "fixed"), default=None, help="robustness.scene_set")
    b.add_argument("--full-rate", action="store_true", help="the config's own dt and horizon (robustness.reduced_rate: false)")
    b.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_set_argument(b)
    dist.add_arguments(b)
    b.set_defaults(func=_cmd_robustness)

    e = sub.add_parser("evaluate", help="paired comparison of methods and bundles on the scene families (docs/evaluate.md)",
                       description="Run every method on the same scenes, keys and fault draws of each scene family of a suite "
                                   "and compare it with the reference, paired per scene: success, SPL, time to success, "
                                   "collisions, final error, minimum clearance and failure reasons with 95%% intervals, written as "
                                   "evaluate.md, evaluate.json, evaluate.png and per_scene.csv.")
    e.add_argument("--suite", default="suite", metavar="FILE|NAME",
                   help="a suite file, or the name of one in configs/evaluate/ (default suite: paper, random, dense, "
                        "realistic, stress, hardware)")
    e.add_argument("--families", default=None, metavar="A,B",
                   help="comma-separated families to run: names from the suite, or family files (default: all of the suite's)")
    e.add_argument("--methods", default=None, metavar="SPEC,SPEC",
                   help="comma-separated method specs [LABEL=]NAME[@BUNDLE]: NAME a controller "
                        f"({', '.join(NAMES)}); @DIR a parameter bundle folder, @trained the committed bundle matching the "
                        "family (default: the suite's methods, covg_mpc,oracle,mppi)")
    e.add_argument("--reference", default=None, metavar="SPEC",
                   help="the method spec every other method is paired against; added to the methods if missing "
                        "(default: the suite's, covg_mpc)")
    e.add_argument("--scenes", type=int, default=None, metavar="N", help="scenes per family (default: each family's own count)")
    e.add_argument("--seed-offset", type=int, default=0, metavar="K",
                   help="added to every family's held-out seed, for fresh draws (default 0; a reserved training seed is refused)")
    e.add_argument("--out", default="out/evaluate", metavar="DIR", help="output folder, replaced atomically (default out/evaluate)")
    e.add_argument("--float64", action="store_true", help="run in float64 (default float32)")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--json", action="store_true", help="print the whole evaluate.json, not the overview table")
    add_set_argument(e, "a config value of every family")
    e.set_defaults(func=_cmd_evaluate)

    from covg_jax import train_cli
    from covg_jax.nmpc import cli as nmpc_cli

    train_cli.register(sub)  # covg train, covg export (docs/training.md, docs/export.md)
    nmpc_cli.register(sub)  # covg iss-bound (paper B, docs/paper_b.md)
    for command in sub.choices.values():  # every command compiles through the persistent cache
        cache.add_arguments(command)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        cache.enable_from_args(args)  # before the first compilation (it touches no XLA backend)
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: no outputs written", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        from covg_jax.distributed import DistributedError

        if not isinstance(exc, DistributedError):
            raise
        print(f"error: {exc}", file=sys.stderr)
        sys.stderr.flush()
        sys.stdout.flush()
        import os

        # skip the interpreter's exit handlers: jax.distributed's shutdown barrier would wait for
        # the lost process and then abort this one
        os._exit(3)


if __name__ == "__main__":
    sys.exit(main())
