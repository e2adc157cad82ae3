"""``covg evaluate``: a paired comparison of methods and parameter bundles on the scene families
the project ships (``configs/evaluate/*.yaml``, docs/evaluate.md).

    suite = load_suite("suite")                       # or a path to a suite file
    fam = suite.families[0]                            # a Family: base config, overrides, seed, scenes
    cfg = family_config(fam)                           # its validated Config
    m = run_method(fam, "covg_mpc@checkpoints/paper_sim", scenes=8)   # per-scene numpy metrics
    d = paired(m["success"], m_ref["success"])        # difference and paired 95% interval
    summary = evaluate(suite, ["covg_mpc", "oracle", "mppi"], "covg_mpc", scenes=16, out="out/evaluate")

**Families.** A family file names a base config (built-in name or path), dotted overrides that
the strict loader checks (``config.replace``), the scene set (``fixed``: the configured scene from
jittered starts, ``random``: the config's generator), a held-out seed and a default scene count.
The seeds are disjoint from the training seeds (:data:`RESERVED_SEEDS`); a family with such a seed
is refused.

**Pairing.** Within a family every method runs on the same scenes, the same episode keys and the
same fault realisations (``sweep.make_scenes`` and the sweep's key schedule from the family seed,
``faults.for_config`` once per family): a family's row of a method is what ``covg sweep`` of the
family config gives with that seed. Differences against the reference are paired per scene:
success and collision as a paired difference of proportions with Newcombe's hybrid score interval
(:func:`paired_proportion`), SPL, time to success and final error with a percentile bootstrap
over scenes at a fixed seed (:func:`paired_bootstrap`).

**Methods** are spec strings ``[LABEL=]NAME[@BUNDLE]`` (:func:`parse_method`): NAME one of
``names.METHODS``; no ``@``: the untrained default parameters; ``@PATH``: a parameter bundle
folder (``bundle.load_bundle``, verified); ``@trained``: the committed bundle whose config
matches the family (``sweep.resolve_params``), the untrained defaults where none does.

Outputs (``out``, written to a partial folder and moved into place at the end): ``evaluate.md``,
``evaluate.json``, ``evaluate.png`` (per family, success and SPL per method with 95% intervals)
and ``per_scene.csv``.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import functools
import json
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax import config as config_mod
from covg_jax.config import (Config, ConfigError, build_dataclass, config_to_dict, read_yaml_file,
                             replace, resolve_config, rule_field)
from covg_jax.control import controllers
from covg_jax.fsutil import atomic_folder
from covg_jax.names import METHODS
from covg_jax.sim import episode as sim, faults as flt, scoring, sweep
from covg_jax.studies.reproduce import markdown_table, wilson

EVAL_DIR = Path(config_mod.__file__).resolve().parent / "configs" / "evaluate"
# seeds in use elsewhere: scenes drawn from them are not held out
RESERVED_SEEDS = {1001: "training scenes (train.train_seed)", 2002: "validation scenes (train.val_seed)",
                  3003: "the held-out evaluation of training"}
BOOTSTRAP_REPS = 2000
BOOTSTRAP_SEED = 0
Z95 = 1.96  # as reproduce.wilson
PER_SCENE_FIELDS = ("valid", "success", "collision", "reason", "spl", "time_to_success_s", "final_error_px", "rmse_px",
                    "path_length_m", "oracle_solvable", "oracle_length_m", "min_clearance_m", "goal_distance_m",
                    "reached_goal", "steps")


# --------------------------------------------------------------------------------------------
# family and suite files
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Family:
    """One scene family (a file of ``configs/evaluate/``). ``overrides`` are dotted config keys and
    values (applied by ``config.replace``, validated); ``source`` is the file it came from."""

    name: str = rule_field()
    base: str = rule_field()  # a built-in config name or a path (relative to the family file)
    seed: int = rule_field(ge=0)  # held-out seed of the scenes, keys and fault draws
    scenes: int = rule_field(64, ge=1)  # default scene count
    scene_set: str = rule_field("random", choices=("random", "fixed"))  # generator, or the configured scene jittered
    description: str = ""
    overrides: tuple[tuple[str, Any], ...] = ()  # not read by the loader (see load_family)
    source: str = ""  # not read by the loader

    def _check(self, path: str) -> None:
        if not self.name or not all(c.isalnum() or c in "_-" for c in self.name):
            raise ConfigError("name", self.name, "a family name is letters, digits, _ and -")
        if self.seed in RESERVED_SEEDS:
            raise ConfigError("seed", self.seed,
                              f"seed in use for {RESERVED_SEEDS[self.seed]}; choose a held-out seed")


@dataclass(frozen=True)
class SuiteFile:
    """A suite file: the families (names in the suite's folder or paths), the default methods
    and the reference."""

    families: tuple[str, ...] = rule_field()
    name: str = "evaluation suite"
    description: str = ""
    methods: tuple[str, ...] = ("covg_mpc", "oracle", "mppi")
    reference: str = "covg_mpc"

    def _check(self, path: str) -> None:
        if not self.families:
            raise ConfigError("families", self.families, "a suite needs at least one family")
        if not self.methods:
            raise ConfigError("methods", self.methods, "a suite needs at least one method")
        for i, m in enumerate(self.methods):
            parse_method(m, f"methods[{i}]")
        parse_method(self.reference, "reference")


@dataclass(frozen=True)
class Suite:
    """A loaded suite: its families resolved."""

    name: str
    description: str
    families: tuple[Family, ...]
    methods: tuple[str, ...]
    reference: str
    source: str = ""

    def family(self, name: str) -> Family:
        for f in self.families:
            if f.name == name:
                return f
        raise ConfigError("--families", name, f"no such family in the suite; choose from {[f.name for f in self.families]}")


class _Map(tuple):
    """A frozen mapping: a tuple of (key, value) pairs (hashable, for the family's overrides)."""


def _freeze(v: Any) -> Any:
    """YAML data made hashable (lists become tuples, mappings :class:`_Map`); :func:`_thaw` undoes it."""
    if isinstance(v, list):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, dict):
        return _Map((k, _freeze(x)) for k, x in v.items())
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, _Map):
        return {k: _thaw(x) for k, x in v}
    return [_thaw(x) for x in v] if isinstance(v, tuple) else v


def _find(path_or_name: str | Path, what: str) -> Path:
    p = Path(path_or_name)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    q = EVAL_DIR / f"{path_or_name}.yaml"
    if not q.exists():
        choices = sorted(x.stem for x in EVAL_DIR.glob("*.yaml"))
        raise ConfigError(what, str(path_or_name), f"no such file or built-in {what.strip('-')} name; choose from {choices}")
    return q


def _in_file(exc: ConfigError, path: Path, prefix: str = "") -> ConfigError:
    """``exc`` with its path prefixed and the file named (one line)."""
    return ConfigError(f"{prefix}{exc.path}", exc.value, f"{exc.reason} (in {path})")


def load_family(path_or_name: str | Path) -> Family:
    """A family file (a path, or a name of ``configs/evaluate/``), validated: unknown keys, bad
    values and bad overrides are a one-line :class:`ConfigError` naming the dotted key and value."""
    path = _find(path_or_name, "family")
    data = read_yaml_file(path, "family")
    if not isinstance(data, dict):
        raise ConfigError("<family>", str(path), "a family file must be a YAML mapping")
    data = dict(data)
    over = data.pop("overrides", None)
    over = {} if over is None else over
    keys = sorted(f.name for f in dataclasses.fields(Family) if f.name != "source")  # source: set below, not read
    for k in data:
        if k not in keys:
            raise ConfigError(k if isinstance(k, str) and k else repr(k), data[k], f"unknown key; expected one of {keys} (in {path})")
    try:
        fam = build_dataclass(Family, data, "")
    except ConfigError as exc:
        raise _in_file(exc, path) from None
    if not isinstance(over, dict):
        raise ConfigError("overrides", over, f"expected a mapping of dotted config keys to values (in {path})")
    for k in over:
        if not isinstance(k, str) or not k:
            raise ConfigError(f"overrides.{k!r}", over[k], f"an override key is a dotted config key such as sim.steps (in {path})")
    fam = dataclasses.replace(fam, overrides=tuple((k, _freeze(v)) for k, v in over.items()), source=str(path))
    family_config(fam)  # base and overrides validated now, not at run time
    return fam


@functools.lru_cache(maxsize=64)
def family_config(family: Family | str) -> Config:
    """The validated config of a family: its base config with its overrides applied."""
    fam = load_family(family) if isinstance(family, str) else family
    src = Path(fam.source) if fam.source else None
    base = fam.base
    p = Path(base)
    if src is not None and not p.is_absolute() and (p.suffix in (".yaml", ".yml")) and (src.parent / p).exists():
        base = str(src.parent / p)
    where = f" (in {src})" if src else ""
    try:
        cfg = resolve_config(base)
    except ConfigError as exc:
        if exc.path in ("<builtin>", "<file>"):
            raise ConfigError("base", fam.base, f"{exc.reason}{where}") from None
        raise ConfigError(f"base:{exc.path}", exc.value, f"{exc.reason}{where}") from None
    if not fam.overrides:
        return cfg
    tree = config_to_dict(cfg)
    for k, v in fam.overrides:
        node = tree
        for part in k.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):  # a whole section would reset its other fields to their defaults
            raise ConfigError(f"overrides.{k}", _thaw(v), f"is a config section; override its fields one by one (e.g. {k}.{next(iter(node))}){where}")
    try:
        return replace(cfg, **{k: _thaw(v) for k, v in fam.overrides})
    except ConfigError as exc:
        # replace names the dotted key for an unknown one; a value error names the field it failed
        raise ConfigError(f"overrides.{exc.path}", exc.value, f"{exc.reason}{where}") from None


def load_suite(path_or_name: str | Path = "suite") -> Suite:
    """A suite file (a path, or a name of ``configs/evaluate/``, default ``suite``) with its
    families loaded (entries are family names in the suite file's folder, or paths)."""
    path = _find(path_or_name, "--suite")
    data = read_yaml_file(path, "suite")
    if not isinstance(data, dict):
        raise ConfigError("<suite>", str(path), "a suite file must be a YAML mapping")
    try:
        sf = build_dataclass(SuiteFile, data, "")
    except ConfigError as exc:
        raise _in_file(exc, path) from None
    fams = []
    for i, entry in enumerate(sf.families):
        p = Path(entry)
        if p.suffix in (".yaml", ".yml"):
            target = p if p.is_absolute() else path.parent / p
        else:
            target = path.parent / f"{entry}.yaml"
        if not target.exists():
            raise ConfigError(f"families[{i}]", entry, f"no family file {target} (in {path})")
        fams.append(load_family(target))
    names = [f.name for f in fams]
    if len(set(names)) != len(names):
        raise ConfigError("families", names, f"family names must be unique (in {path})")
    return Suite(sf.name, sf.description, tuple(fams), sf.methods, sf.reference, str(path))


# --------------------------------------------------------------------------------------------
# methods
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MethodSpec:
    """A parsed method spec ``[LABEL=]NAME[@BUNDLE]``."""

    spec: str
    name: str  # a controller of names.METHODS
    bundle: str | None  # None: untrained defaults; "trained": the committed matching bundle; else a folder
    label: str


def parse_method(spec: str, where: str = "--methods") -> MethodSpec:
    """Parse ``[LABEL=]NAME[@BUNDLE]`` (see the module docstring); an unknown name or a bundle on
    a controller without learnable parameters is a :class:`ConfigError` at ``where``."""
    if isinstance(spec, MethodSpec):
        return spec
    if not isinstance(spec, str) or not spec.strip():
        raise ConfigError(where, spec, "a method spec is [LABEL=]NAME[@BUNDLE]")
    s = spec.strip()
    label = None
    if "=" in s.split("@", 1)[0]:
        label, s = (x.strip() for x in s.split("=", 1))
        if not label:
            raise ConfigError(where, spec, "empty label before '='")
    name, _, bundle = s.partition("@")
    name, bundle = name.strip(), bundle.strip() or None
    if name not in METHODS:
        raise ConfigError(where, spec, f"unknown controller {name!r}; choose from {list(METHODS)}")
    if bundle is not None and METHODS[name].policy != "covg":
        raise ConfigError(where, spec, f"{name} has no learnable parameters; a bundle applies to the CoVG-MPC methods only")
    if bundle == "untrained":
        bundle = None
    if label is None:
        label = controllers.label(name)
        if bundle == "trained":
            label += " [trained]"
        elif bundle is not None:
            label += f" [{Path(bundle).name or bundle}]"
    return MethodSpec(spec, name, bundle, label)


def _bundle_path(bundle: str) -> Path:
    from covg_jax import bundle as bundle_mod

    p = Path(bundle)
    if p.is_dir() or p.is_absolute():
        return p
    alt = bundle_mod.CHECKPOINTS_DIR.parent / p  # checkpoints/... from an installed package's checkout
    return alt if alt.is_dir() else p


def method_params(ms: MethodSpec, cfg: Config, dtype=jnp.float32):
    """``(params, source)`` of a method spec for the method's config ``cfg``."""
    if ms.bundle is None:
        return sweep.resolve_params(cfg, "untrained", dtype)
    if ms.bundle == "trained":
        return sweep.resolve_params(cfg, None, dtype)
    from covg_jax import bundle as bundle_mod

    path = _bundle_path(ms.bundle)
    try:
        _, bcfg, params = bundle_mod.load_bundle(path, dtype)
    except (bundle_mod.BundleError, OSError) as exc:
        raise ConfigError("--methods", ms.spec, f"bundle not usable: {exc}") from None
    source = f"bundle {path}"
    if not bundle_mod.compatible(cfg, bcfg):
        source += " (trained for another config: camera, robot, lidar, dt or CoVG-MPC settings differ from the family's)"
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params), source


# --------------------------------------------------------------------------------------------
# running a family
# --------------------------------------------------------------------------------------------
run_config = sweep.run_config  # the config episodes compile for (faults and generator settings stripped)


@dataclass(frozen=True)
class FamilyInputs:
    """A family's shared inputs: scenes, episode keys and fault draws of every method, and the
    oracle reference (solvable, shortest path length L*) per scene."""

    cfg: Config  # the family config
    run_cfg: Config  # run_config(cfg)
    scenes: Any
    keys: Any
    faults: Any  # faults.FaultParams per scene, or None
    solvable: np.ndarray
    oracle_length_m: np.ndarray
    seed: int
    n: int


def family_inputs(family: Family, scenes: int | None = None, seed: int | None = None, dtype=jnp.float32) -> FamilyInputs:
    """Scenes, keys, fault draws and the oracle reference of ``family`` (the sweep's schedule:
    ``sweep.make_scenes(cfg, n, seed)``, keys ``split(fold_in(PRNGKey(seed), 2), n)``)."""
    n = family.scenes if scenes is None else int(scenes)
    if n < 1:
        raise ConfigError("--scenes", n, "must be >= 1")
    seed = family.seed if seed is None else int(seed)
    cfg = family_config(family)
    sc = sweep.make_scenes(cfg, n, seed, fixed=family.scene_set == "fixed", dtype=dtype)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 2), n)
    fp = flt.for_config(cfg, keys, dtype)
    rc = run_config(cfg)
    solvable, L = scoring.oracle_references(rc, sc)
    return FamilyInputs(cfg, rc, sc, keys, fp, solvable, L, seed, n)


def _per_scene(m, inputs: FamilyInputs) -> dict[str, np.ndarray]:
    valid = np.asarray(m.valid, bool)
    success = np.asarray(m.success, bool)
    t = np.asarray(m.time_to_success_s, float)
    return {
        "valid": valid,
        "success": success,
        "collision": np.asarray(m.collision, bool),
        "reason": np.asarray(scoring.reason_names(m.reason)),
        "spl": scoring.spl(success, m.path_length_m, inputs.oracle_length_m),
        "time_to_success_s": np.where(success & np.isfinite(t), t, np.nan),
        "final_error_px": np.asarray(m.final_error_px, float),
        "rmse_px": np.asarray(m.rmse_px, float),
        "path_length_m": np.asarray(m.path_length_m, float),
        "oracle_solvable": np.asarray(inputs.solvable, bool),
        "oracle_length_m": np.asarray(inputs.oracle_length_m, float),
        "min_clearance_m": np.asarray(m.min_clearance_m, float),
        "goal_distance_m": np.asarray(m.goal_distance_m, float),
        "reached_goal": np.asarray(m.reached_goal, bool),
        "steps": np.asarray(m.steps, int),
    }


def run_inputs(inputs: FamilyInputs, method: str | MethodSpec, params=None, dtype=jnp.float32, progress=None,
               timings: dict | None = None) -> tuple[dict[str, np.ndarray], str]:
    """``(per-scene metrics, parameter source)`` of one method on a family's shared inputs."""
    ms = parse_method(method)
    cfg_m = controllers.configure(inputs.run_cfg, ms.name)
    if params is not None:
        source = "given"
    else:
        params, source = method_params(ms, cfg_m, dtype)
    m = sim.run_batch(cfg_m, params, inputs.scenes, inputs.keys, mesh=sim.scene_mesh(), faults=inputs.faults,
                      progress=progress, timings=timings)
    return _per_scene(m, inputs), source


def run_method(family: Family | str, method: str | MethodSpec, scenes: int | None = None, seed: int | None = None,
               params=None, dtype=jnp.float32) -> dict[str, np.ndarray]:
    """Per-scene numpy metrics (:data:`PER_SCENE_FIELDS`) of ``method`` (a spec string, see
    :func:`parse_method`) on ``scenes`` scenes (default the family's) of ``family`` (a Family or
    a family file name / path) with ``seed`` (default the family's). ``params``: explicit
    ``ControllerParams`` instead of the spec's. Two calls with the same family, scenes and seed
    are paired (same scenes, keys and fault draws)."""
    fam = load_family(family) if isinstance(family, str) else family
    return run_inputs(family_inputs(fam, scenes, seed, dtype), method, params, dtype)[0]


# --------------------------------------------------------------------------------------------
# paired statistics
# --------------------------------------------------------------------------------------------
def paired_proportion(a, b, z: float = Z95) -> dict:
    """Paired difference of proportions p_a - p_b of two boolean arrays over the same units, with
    Newcombe's hybrid score interval for paired data (Newcombe 1998, method 10: the Wilson
    intervals of both margins combined with the phi correlation of the 2x2 table)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    n = len(a)
    if n == 0:
        return {"diff": float("nan"), "ci95": [float("nan"), float("nan")], "n": 0, "a_only": 0, "b_only": 0}
    n11, n10 = int(np.sum(a & b)), int(np.sum(a & ~b))
    n01, n00 = int(np.sum(~a & b)), int(np.sum(~a & ~b))
    p1, p2 = (n11 + n10) / n, (n11 + n01) / n
    l1, u1 = wilson(n11 + n10, n, z)
    l2, u2 = wilson(n11 + n01, n, z)
    den = (n11 + n10) * (n01 + n00) * (n11 + n01) * (n10 + n00)
    phi = (n11 * n00 - n10 * n01) / math.sqrt(den) if den > 0 else 0.0
    d = p1 - p2
    lo = d - math.sqrt(max((p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2, 0.0))
    hi = d + math.sqrt(max((u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2, 0.0))
    return {"diff": d, "ci95": [max(lo, -1.0), min(hi, 1.0)], "n": n, "a_only": n10, "b_only": n01}


def paired_bootstrap(a, b, stat: str = "mean", reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> dict:
    """``stat`` (mean or median) of the per-unit differences a - b over the units where both are
    finite, with its 95% percentile-bootstrap interval (units resampled with replacement,
    ``reps`` resamples, a fixed ``seed``)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ok = np.isfinite(a) & np.isfinite(b)
    d = (a - b)[ok]
    n = len(d)
    if n == 0:
        return {"diff": float("nan"), "ci95": [float("nan"), float("nan")], "n": 0}
    f = {"mean": np.mean, "median": np.median}[stat]
    idx = np.random.default_rng(seed).integers(0, n, size=(reps, n))
    boot = f(d[idx], axis=1)
    return {"diff": float(f(d)), "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))], "n": n}


def paired(a, b, stat: str | None = None, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> dict:
    """The paired difference a - b and its 95% interval: boolean arrays as a paired difference of
    proportions (:func:`paired_proportion`), numbers by the bootstrap over units
    (:func:`paired_bootstrap`, ``stat`` mean by default)."""
    a_, b_ = np.asarray(a), np.asarray(b)
    if a_.shape != b_.shape:
        raise ValueError(f"paired arrays differ in shape: {a_.shape} vs {b_.shape}")
    if stat is None and a_.dtype == bool and b_.dtype == bool:
        return paired_proportion(a_, b_)
    return paired_bootstrap(a_, b_, stat or "mean", reps, seed)


def bootstrap_mean(x, reps: int = BOOTSTRAP_REPS, seed: int = BOOTSTRAP_SEED) -> dict:
    """Mean of the finite values and its 95% percentile-bootstrap interval."""
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": float("nan"), "ci95": [float("nan"), float("nan")], "n": 0}
    boot = np.mean(x[np.random.default_rng(seed).integers(0, len(x), size=(reps, len(x)))], axis=1)
    return {"mean": float(np.mean(x)), "ci95": [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))], "n": len(x)}


def _rate(mask) -> dict:
    k, n = int(np.sum(mask)), len(mask)
    return {"k": k, "n": n, "rate": k / n if n else float("nan"), "ci95": list(wilson(k, n))}


def _median(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if len(x) else float("nan")


def method_summary(m: dict, ref: dict | None, valid: np.ndarray) -> dict:
    """One method's figures on a family (valid scenes only) and, if ``ref`` is given, its paired
    differences against the reference."""
    v = np.asarray(valid, bool)
    sel = {k: np.asarray(x)[v] for k, x in m.items()}
    reasons = {}
    for r in sim.REASONS:
        c = int(np.sum(sel["reason"] == r))
        if c:
            reasons[r] = c
    out = {
        "scenes": int(v.sum()),
        "success": _rate(sel["success"]),
        "spl": bootstrap_mean(sel["spl"]),
        "time_to_success_s_median": _median(sel["time_to_success_s"]),
        "collision": _rate(sel["collision"]),
        "final_error_px_median": _median(sel["final_error_px"]),
        "min_clearance_m_median": _median(sel["min_clearance_m"]),
        "reasons": reasons,
    }
    if ref is not None:
        r = {k: np.asarray(x)[v] for k, x in ref.items()}
        out["vs_reference"] = {
            "success": paired(sel["success"], r["success"]),
            "spl": paired(sel["spl"], r["spl"]),
            "time_to_success_s": paired(sel["time_to_success_s"], r["time_to_success_s"], "median"),
            "collision": paired(sel["collision"], r["collision"]),
            "final_error_px": paired(sel["final_error_px"], r["final_error_px"], "median"),
            "min_clearance_m": paired(sel["min_clearance_m"], r["min_clearance_m"], "median"),
        }
    return out


# --------------------------------------------------------------------------------------------
# the whole evaluation
# --------------------------------------------------------------------------------------------
def evaluate(suite: Suite | str = "suite", methods=None, reference: str | None = None, scenes: int | None = None,
             out: str | Path | None = "out/evaluate", seed_offset: int = 0, families=None, dtype=jnp.float32,
             progress: bool = True, sets: dict | None = None) -> dict:
    """Run every method on every family of ``suite`` (paired) and write ``evaluate.md``,
    ``evaluate.json``, ``evaluate.png`` and ``per_scene.csv`` to ``out`` (None: write nothing).

    ``methods``: spec strings (default the suite's); ``reference``: the spec every other method is
    paired against (default the suite's; added to the methods when missing); ``scenes``: scenes per
    family (default each family's); ``seed_offset``: added to every family seed (fresh held-out
    draws; a sum that hits a reserved seed is refused); ``families``: names (or family files) to
    run, default all of the suite's; ``sets``: dotted config overrides (``--set KEY=VALUE``, parsed
    by ``config.parse_sets``) applied to every family after its own. Returns the summary written to
    ``evaluate.json``."""
    t_start = time.perf_counter()
    suite = load_suite(suite) if isinstance(suite, (str, Path)) else suite
    specs = [parse_method(s) for s in (methods if methods is not None else suite.methods)]
    ref = parse_method(reference if reference is not None else suite.reference, "--reference")
    if ref.spec not in [s.spec for s in specs]:
        specs.insert(0, ref)
    labels = [s.label for s in specs]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise ConfigError("--methods", dup, "two methods have the same label; name them LABEL=SPEC")
    ref_label = next(s.label for s in specs if s.spec == ref.spec)
    if families is None:
        fams = list(suite.families)
    else:
        fams = []
        for f in families:
            fams.append(f if isinstance(f, Family) else (suite.family(f) if f in [x.name for x in suite.families] else load_family(f)))
    if not fams:
        raise ConfigError("--families", families, "needs at least one family")
    if sets:
        for f in fams:
            replace(family_config(f), **sets)  # an unknown key or bad value names the key, before any compilation
        fams = [dataclasses.replace(f, overrides=f.overrides + tuple((k, _freeze(v)) for k, v in sets.items())) for f in fams]
    if scenes is not None and int(scenes) < 1:
        raise ConfigError("--scenes", scenes, "must be >= 1")
    for f in fams:
        s = f.seed + int(seed_offset)
        if s < 0 or s in RESERVED_SEEDS:
            why = "negative" if s < 0 else f"in use for {RESERVED_SEEDS[s]}"
            raise ConfigError("--seed-offset", seed_offset, f"family {f.name}'s seed {f.seed} + offset = {s} is {why}")

    bar = None
    if progress:
        from tqdm import tqdm

        total = sum((f.scenes if scenes is None else int(scenes)) * family_config(f).sim.steps for f in fams) * len(specs)
        bar = tqdm(total=total, unit="scene-step", unit_scale=True, desc="evaluate")
    results, per_scene, timing, sources = {}, {}, {}, {}
    try:
        for fam in fams:
            t0 = time.perf_counter()
            inputs = family_inputs(fam, scenes, fam.seed + int(seed_offset), dtype)
            t_inputs = time.perf_counter() - t0
            per_scene[fam.name], sources[fam.name], timing[fam.name] = {}, {}, {"inputs_s": t_inputs}
            for ms in specs:
                if bar is not None:
                    bar.set_description(f"evaluate {fam.name} {ms.name}")
                done0 = bar.n if bar is not None else 0
                tm: dict = {}
                t1 = time.perf_counter()
                tick = (lambda d, t, b=bar, o=done0: b.update(o + d - b.n)) if bar is not None else None
                per_scene[fam.name][ms.label], sources[fam.name][ms.label] = run_inputs(inputs, ms, dtype=dtype, progress=tick, timings=tm)
                timing[fam.name][ms.label] = {"wall_s": time.perf_counter() - t1, "compile_s": tm.get("compile_s")}
            valid = np.asarray(inputs.scenes.valid, bool)
            cfg = inputs.cfg
            ref_m = per_scene[fam.name][ref_label]
            results[fam.name] = {
                "description": fam.description, "source": fam.source, "base": fam.base, "scene_set": fam.scene_set,
                "seed": inputs.seed, "scenes": inputs.n, "valid_scenes": int(valid.sum()),
                "oracle_solvable": int(np.sum(inputs.solvable & valid)),
                "overrides": {k: _thaw(v) for k, v in fam.overrides},
                "dt_s": cfg.sim.dt, "steps": cfg.sim.steps, "episode_s": cfg.sim.steps * cfg.sim.dt,
                "horizon": cfg.controller.horizon, "end_on_success": cfg.sim.end_on_success,
                "methods": {ms.label: dict(method_summary(per_scene[fam.name][ms.label], None if ms.label == ref_label else ref_m, valid),
                                           spec=ms.spec, controller=ms.name, params=sources[fam.name][ms.label])
                            for ms in specs},
            }
    finally:
        if bar is not None:
            bar.close()
    summary = {
        "settings": {
            "suite": suite.name, "suite_source": suite.source, "families": [f.name for f in fams],
            "methods": [{"label": s.label, "spec": s.spec} for s in specs], "reference": ref_label,
            "scenes": scenes, "seed_offset": int(seed_offset), "dtype": jnp.dtype(dtype).name,
            "bootstrap": {"reps": BOOTSTRAP_REPS, "seed": BOOTSTRAP_SEED},
            "date": datetime.date.today().isoformat(),
        },
        "families": results,
        "timing": {"families": timing, "total_s": time.perf_counter() - t_start},
    }
    if out is None:
        return summary
    with atomic_folder(Path(out)) as partial:
        write_per_scene(partial / "per_scene.csv", per_scene, specs)
        try:  # a figure must not lose the computed report (render() redraws it from evaluate.json)
            figure(summary, partial / "evaluate.png")
        except Exception as exc:  # noqa: BLE001
            warnings.warn(f"evaluate.png not written ({type(exc).__name__}: {exc}); the tables and per_scene.csv are", stacklevel=2)
        summary["timing"]["total_s"] = time.perf_counter() - t_start
        (partial / "evaluate.md").write_text(markdown(summary))
        (partial / "evaluate.json").write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    return summary


def render(out: str | Path) -> None:
    """Rewrite ``evaluate.md`` and ``evaluate.png`` of an output folder from its ``evaluate.json``
    (after a change of the report's layout; the numbers are those of the run)."""
    out = Path(out)

    def nan(x):
        if isinstance(x, dict):
            return {k: nan(v) for k, v in x.items()}
        if isinstance(x, list):
            return [nan(v) for v in x]
        return float("nan") if x is None else x

    summary = nan(json.loads((out / "evaluate.json").read_text()))
    figure(summary, out / "evaluate.png")
    (out / "evaluate.md").write_text(markdown(summary))


def _jsonable(x):
    """NaN and inf as null (strict JSON)."""
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    return x


# --------------------------------------------------------------------------------------------
# outputs
# --------------------------------------------------------------------------------------------
_BOOL_FIELDS = ("valid", "success", "collision", "oracle_solvable", "reached_goal")


def read_per_scene(path: str | Path) -> dict[str, dict[str, dict[str, np.ndarray]]]:
    """``per_scene.csv`` read back as :func:`write_per_scene` got it: family -> method label ->
    field (:data:`PER_SCENE_FIELDS`) -> per-scene array (blank cells NaN)."""
    out: dict = {}
    with open(path, newline="") as fh:
        for r in csv.DictReader(fh):
            m = out.setdefault(r["family"], {}).setdefault(r["method"], {f: [] for f in PER_SCENE_FIELDS})
            for f in PER_SCENE_FIELDS:
                m[f].append(r[f])
    conv = {f: (lambda c: np.asarray(c) == "1") for f in _BOOL_FIELDS}
    conv.update(reason=np.asarray, steps=lambda c: np.asarray(c, int))
    as_float = lambda c: np.asarray([float(x) if x != "" else np.nan for x in c])
    return {fam: {lab: {f: conv.get(f, as_float)(c) for f, c in m.items()} for lab, m in by.items()} for fam, by in out.items()}


def write_per_scene(path: Path, per_scene: dict, specs) -> None:
    """One row per family, method and scene."""
    spec_of = {s.label: s.spec for s in specs}
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(("family", "method", "spec", "scene") + PER_SCENE_FIELDS)
        for fam, by_method in per_scene.items():
            for label, m in by_method.items():
                for i in range(len(m["valid"])):
                    row = [fam, label, spec_of[label], i]
                    for f in PER_SCENE_FIELDS:
                        v = m[f][i]
                        if isinstance(v, (bool, np.bool_)):
                            row.append(int(v))
                        elif isinstance(v, (int, np.integer)):
                            row.append(int(v))
                        elif isinstance(v, str):
                            row.append(v)
                        else:
                            row.append(f"{float(v):.6g}" if math.isfinite(float(v)) else "")
                    w.writerow(row)


def _pct(d: dict) -> str:
    if not d["n"]:
        return "—"
    return f"{100 * d['rate']:.1f} [{100 * d['ci95'][0]:.0f}, {100 * d['ci95'][1]:.0f}]"


def _delta(d: dict | None, scale: float = 1.0, nd: int = 1, unit: str = "") -> str:
    if d is None:
        return "(reference)"
    if not d["n"] or not math.isfinite(d["diff"]):
        return "—"
    lo, hi = d["ci95"]
    return f"{scale * d['diff']:+.{nd}f}{unit} [{scale * lo:+.{nd}f}, {scale * hi:+.{nd}f}]"


def _num(x: float, nd: int = 2) -> str:
    return f"{x:.{nd}f}" if math.isfinite(x) else "—"


def family_table(fr: dict) -> str:
    """The Markdown table of one family: a row per method."""
    header = ["method", "success % [95% CI]", "Δ success pp [95% CI]", "SPL [95% CI]", "Δ SPL [95% CI]",
              "time to success s (median)", "Δ time s (median) [95% CI]", "collision % [95% CI]", "Δ collision pp [95% CI]",
              "final error px (median)", "Δ final error px (median) [95% CI]", "min clearance m (median)",
              "Δ min clearance m (median) [95% CI]", "end reasons other than success (scenes)"]
    rows = []
    for label, r in fr["methods"].items():
        vs = r.get("vs_reference")
        g = (lambda k: vs[k]) if vs else (lambda k: None)  # noqa: E731
        spl = r["spl"]
        spl_s = f"{spl['mean']:.3f} [{spl['ci95'][0]:.3f}, {spl['ci95'][1]:.3f}]" if spl["n"] else "—"
        fails = ", ".join(f"{k} {v}" for k, v in r["reasons"].items() if k != "success") or "none"
        rows.append([label, _pct(r["success"]), _delta(g("success"), 100), spl_s, _delta(g("spl"), 1, 3),
                     _num(r["time_to_success_s_median"], 1), _delta(g("time_to_success_s"), 1, 1), _pct(r["collision"]),
                     _delta(g("collision"), 100), _num(r["final_error_px_median"], 2), _delta(g("final_error_px"), 1, 2),
                     _num(r.get("min_clearance_m_median", float("nan")), 3), _delta(vs.get("min_clearance_m", {"n": 0}) if vs else None, 1, 3), fails])
    return markdown_table(header, rows)


def markdown(summary: dict) -> str:
    s, fams = summary["settings"], summary["families"]
    labels = [m["label"] for m in s["methods"]]
    lines = [
        f"# Evaluation: {s['suite']}\n",
        "Methods: " + ", ".join(f"{m['label']} (`{m['spec']}`)" for m in s["methods"]) + f"; reference: **{s['reference']}**. "
        f"{s['dtype']}, seed offset {s['seed_offset']}, {s['date']}. Every method runs on the same scenes, episode keys and "
        f"fault draws of a family; Δ = method − reference, paired per scene (success and collision: Newcombe's paired "
        f"score interval; SPL (mean), time to success (median, scenes both solved), final error and the episode's "
        f"minimum footprint clearance (medians): "
        f"{s['bootstrap']['reps']}-resample bootstrap over scenes, seed {s['bootstrap']['seed']}).\n",
        "## Overview: success % / mean SPL\n",
    ]
    header = ["family", "scenes"] + labels
    rows = []
    for name, fr in fams.items():
        rows.append([name, str(fr["valid_scenes"])] + [
            f"{100 * fr['methods'][lb]['success']['rate']:.0f} / {_num(fr['methods'][lb]['spl']['mean'], 3)}" for lb in labels])
    lines.append(markdown_table(header, rows))
    for name, fr in fams.items():
        rate = f"{1 / fr['dt_s']:.0f} Hz, H = {fr['horizon']}, {fr['episode_s']:g} s episodes" + ("" if fr["end_on_success"] else (
            ", tracking to the end (success: declared once, RMS error <= sim.success_px held sim.success_hold; "
            "the episode goes on and its end reason says how it ended)"))
        over = ", ".join(f"`{k}: {v}`" for k, v in fr["overrides"].items()) or "none"
        lines += [
            f"\n## {name}: {fr['description']}\n",
            f"Base `{fr['base']}`, {'jittered starts of the configured scene' if fr['scene_set'] == 'fixed' else 'random scenes of the generator'}, "
            f"seed {fr['seed']}, {fr['valid_scenes']} valid scenes of {fr['scenes']} ({fr['oracle_solvable']} solvable by the oracle), "
            f"{rate}. Overrides: {over}.\n",
            family_table(fr),
        ]
        notes = [f"{lb}: {r['params']}" for lb, r in fr["methods"].items() if METHODS[r["controller"]].policy == "covg"]
        if notes:
            lines.append("Parameters: " + "; ".join(notes) + ".\n")
    t = summary["timing"]
    lines.append(f"\nWall time {t['total_s']:.0f} s (" + ", ".join(
        f"{f}: " + " / ".join(f"{v['wall_s']:.0f}" for k, v in ft.items() if k != "inputs_s") + " s" for f, ft in t["families"].items())
        + ", per method in the order above).\n")
    lines.append("\n![success and SPL per family](evaluate.png)\n")
    return "\n".join(lines)


def figure(summary: dict, path: Path) -> Path:
    """One figure: a column per family, success (Wilson 95%) and mean SPL (bootstrap 95%) per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fams = summary["families"]
    labels = [m["label"] for m in summary["settings"]["methods"]]
    F = len(fams)
    fig, axes = plt.subplots(2, F, figsize=(max(2.6 * F, 4.0), 5.6), squeeze=False, sharey="row")
    colours = plt.get_cmap("tab10")
    x = np.arange(len(labels))
    for j, (name, fr) in enumerate(fams.items()):
        for row, key in enumerate(("success", "spl")):
            ax = axes[row][j]
            for i, lb in enumerate(labels):
                r = fr["methods"][lb][key]
                y = r["rate"] if key == "success" else r["mean"]
                lo, hi = r["ci95"]
                if not math.isfinite(y):
                    continue
                ax.bar(i, y, 0.7, color=colours(i % 10), label=lb if j == 0 and row == 0 else None)
                # an interval can miss its point estimate by round-off (a bootstrap of equal values)
                ax.errorbar(i, y, yerr=[[max(y - lo, 0.0)], [max(hi - y, 0.0)]], color="k", capsize=3, lw=1)
                ax.text(i, 0.02, f"{100 * y:.0f}%" if key == "success" else f"{y:.2f}", ha="center", va="bottom",
                        fontsize=7, color="white" if y > 0.1 else "k")
            ax.set_ylim(0, 1.05)
            ax.set_xticks(x, [""] * len(labels))
            ax.grid(alpha=0.3, axis="y")
            if row == 0:
                ax.set_title(f"{name} ({fr['valid_scenes']} scenes)", fontsize=9)
            if j == 0:
                ax.set_ylabel("success rate (Wilson 95%)" if key == "success" else "mean SPL (bootstrap 95%)", fontsize=8)
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="lower center", ncol=min(len(labels), 4), fontsize=8)
    fig.suptitle(f"{summary['settings']['suite']}: paired scenes per family", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 0.95))
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
