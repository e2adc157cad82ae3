"""``covg train`` and ``covg export`` subcommands (wired into ``covg_jax.cli`` by ``register``).

    covg train CONFIG [--out DIR] [--resume] [--no-progress] [--stop-after N]   (TD stages, or the ES for a file with `es`)
               [--coordinator HOST:PORT --num-processes N --process-id I]   (docs/scaling.md)
    covg export CHECKPOINT --out BUNDLE [--dtype float64|float32] [--no-function]

CONFIG is a training YAML (``configs/train_*.yaml``: ``base``, ``overrides``, ``train``).
CHECKPOINT is a training output folder (its newest good checkpoint of the last stage is used).
Exit status: 0 on success, 2 on a config or checkpoint error (the message names the field or the
checkpoint and what is wrong with it), 3 when a process of a multi-process run is lost (one line
naming it; ``covg_jax.cli.main``).
"""

from __future__ import annotations

import json
import resource
import sys
import time


def _peak_rss_mib() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    return r / 1024.0


def _cmd_train(args) -> int:
    from covg_jax import distributed as dist
    from covg_jax.learn.checkpoint import CheckpointError
    from covg_jax.config import ConfigError

    try:
        if args.stop_after is not None and args.stop_after < 1:
            raise ConfigError("--stop-after", args.stop_after, "must be >= 1")
        dist.join(args)  # before anything touches the XLA backend (module-level constants do, on import)
        from covg_jax.learn import train

        if is_es_file(args.config):
            return _cmd_train_es(args)
        cfg, tc, raw = train.load_train_config(args.config, args.set)  # the file, then --set (strict; train.* keys set the training)
        out = args.out or f"out/train_{__import__('pathlib').Path(args.config).stem}"
        t0 = time.perf_counter()
        summary = train.train(cfg, tc, out, resume=args.resume, raw=raw, progress=not args.no_progress,
                              stop_after=args.stop_after, checkpoint_at_stop=True)
    except (ConfigError, CheckpointError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary.pop("params", None)
    if not dist.is_writer():
        import jax

        print(f"process {jax.process_index()}: done (process 0 writes {out})")
        return 0
    summary["wall_s"] = time.perf_counter() - t0
    summary["peak_rss_mib"] = _peak_rss_mib()
    print(json.dumps(summary, indent=2, default=float))
    if summary.get("interrupted"):
        print(f"stopped after {args.stop_after} update(s) (--stop-after), the last one checkpointed in {out}/; "
              f"continue with: covg train {args.config} --out {out} --resume")
        return 0
    print(f"wrote {out}/ (checkpoints per stage, curves_*.csv / .png); export with: covg export {out} --out BUNDLE")
    return 0


def is_es_file(path) -> bool:
    """True for an evolution-strategy training file (it has an ``es`` section, docs/training.md)."""
    from covg_jax.config import read_yaml_file

    raw = read_yaml_file(path)
    return isinstance(raw, dict) and "es" in raw


def load_es_file(path, sets=None):
    """``(ESConfig, [Distribution], raw)`` from an ES training file: ``families`` (names or paths of
    evaluation families, whose held-out seeds are replaced by the ES's training seeds), ``overrides``
    (dotted keys applied to every family config, strict) and ``es`` (``learn.es.ESConfig``, strict);
    ``sets`` (``--set KEY=VALUE`` strings) are applied after the file's ``overrides``; a key under
    ``es.`` sets that field of the ``es`` section instead (``--set es.seed=43000``: a second
    training run from another seed, the same strict checks)."""
    from covg_jax.config import ConfigError, build_dataclass, read_yaml_file, replace
    from covg_jax.learn import es
    from covg_jax.studies import evaluate as ev

    raw = read_yaml_file(path)
    unknown = sorted(set(raw) - {"families", "overrides", "es", "description"})
    if unknown:
        raise ConfigError(unknown[0], raw[unknown[0]], f"unknown key in the ES training file {path} (known: description, families, overrides, es)")
    fams = raw.get("families")
    if not isinstance(fams, list) or not fams or not all(isinstance(f, str) for f in fams):
        raise ConfigError("families", fams, "a non-empty list of evaluation family names or paths")
    ov = raw.get("overrides") or {}
    if not isinstance(ov, dict):
        raise ConfigError("overrides", ov, "a mapping of dotted config keys to values")
    from covg_jax.config import parse_sets

    es_raw = dict(raw.get("es") or {})
    if sets:
        parsed = parse_sets(sets)
        es_raw.update({k[3:]: v for k, v in parsed.items() if k.startswith("es.")})
        ov = {**ov, **{k: v for k, v in parsed.items() if not k.startswith("es.")}}
        raw = dict(raw, set=list(sets), es=es_raw)
    esc = build_dataclass(es.ESConfig, es_raw, "es")
    dists = []
    for name in fams:
        fam = ev.load_family(name)
        cfg = ev.family_config(fam)
        if ov:
            cfg = replace(cfg, **ov)
        dists.append(es.Distribution(fam.name, cfg, fam.scene_set == "fixed"))
    return esc, dists, raw


def _cmd_train_es(args) -> int:
    from pathlib import Path

    from covg_jax import bundle
    from covg_jax.learn import es
    from covg_jax.sim import faults as flt

    from covg_jax import distributed as dist
    from covg_jax.config import ConfigError

    esc, dists, raw = load_es_file(args.config, args.set)
    out = Path(args.out or f"out/train_{Path(args.config).stem}")
    t0 = time.perf_counter()
    summary = es.train_es(dists, esc, out, resume=args.resume, progress=not args.no_progress, stop_after=args.stop_after)
    params = summary.pop("params")
    if not dist.is_writer():  # across processes: process 0 writes run.json, the bundle and the summary
        import jax

        print(f"process {jax.process_index()}: done (process 0 writes {out})")
        return 0
    (out / "run.json").write_text(json.dumps({"config": raw, "families": [d.name for d in dists]}, indent=1, default=str) + "\n")
    summary["wall_s"] = time.perf_counter() - t0
    summary["peak_rss_mib"] = _peak_rss_mib()
    if not summary["interrupted"]:
        cfg_b = flt.strip(dists[0].cfg)
        bundle.write_bundle(out / "bundle", cfg_b, params, ("float64", "float32"),
                            source={"es": raw.get("es"), "families": [d.name for d in dists], "generations": summary["generations"]})
        summary["bundle"] = str(out / "bundle")
    print(json.dumps(summary, indent=2, default=float))
    if summary["interrupted"]:
        print(f"stopped after {args.stop_after} generation(s) (--stop-after), the last one checkpointed in {out}/; "
              f"continue with: covg train {args.config} --out {out} --resume")
        return 0
    print(f"wrote {out}/ (history.jsonl, curves.csv / .png, the bundle {out}/bundle)")
    return 0


def _cmd_export(args) -> int:
    from covg_jax.learn.checkpoint import CheckpointError
    from covg_jax.config import ConfigError

    try:
        from covg_jax.bundle import BundleError
        from covg_jax.learn.export import export_checkpoint

        path = export_checkpoint(args.checkpoint, args.out, dtype=tuple(args.dtype), with_function=not args.no_function)
    except (ConfigError, CheckpointError, BundleError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    man = json.loads((path / "manifest.json").read_text())
    print(json.dumps({k: man[k] for k in ("format_version", "library_version", "content_sha256", "dtype", "source")}, indent=2))
    print(f"wrote bundle {path}")
    return 0


def register(subparsers) -> None:
    """Add the ``train`` and ``export`` subcommands to an ``argparse`` subparsers object."""
    t = subparsers.add_parser("train", help="offline pretraining: the critic and the RBF risk map (TD, gradients through the QP), "
                                            "or the context map by an evolution strategy (docs/training.md)")
    t.add_argument("config", help="training YAML, e.g. configs/train_paper_sim.yaml (TD stages) or configs/train_es.yaml "
                                  "(a file with an `es` section: the evolution strategy over the evaluation families)")
    t.add_argument("--out", default=None, help="output folder (default out/train_<config name>)")
    t.add_argument("--resume", action="store_true", help="continue from the newest good checkpoint in --out")
    t.add_argument("--no-progress", action="store_true", help="no progress bars")
    t.add_argument("--stop-after", type=int, default=None, metavar="N",
                   help="stop after N updates in this call, the last one checkpointed (a time box; --resume continues)")
    from covg_jax import distributed as dist
    from covg_jax.config import add_set_argument

    add_set_argument(t, "a value of the training runs' covg config", "; applied after the file's overrides; keys under train. set the training (--set train.critic.lr=0.1), in an ES file keys under es. its es section (--set es.seed=43000)")

    dist.add_arguments(t)
    t.set_defaults(func=_cmd_train)

    e = subparsers.add_parser("export", help="write a deployable bundle from a training output folder (docs/export.md)")
    e.add_argument("checkpoint", help="training output folder (covg train --out DIR)")
    e.add_argument("--out", required=True, help="bundle folder to write")
    e.add_argument("--dtype", default=["float64"], nargs="+", choices=("float64", "float32"),
                   help="dtype(s) of the serialized step function(s); the first is the bundle's default")
    e.add_argument("--no-function", action="store_true", help="parameters and manifest only, no serialized jax.export function")
    e.set_defaults(func=_cmd_export)
