"""Training settings: the ``train:`` section of a ``configs/train_*.yaml`` (:class:`TrainConfig`) and
the training file's loader (``base`` / ``overrides`` / ``train``), strict: an unknown key or a bad
value is a one-line :class:`ConfigError` naming it."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from covg_jax.control import context as _context
from covg_jax.config import (Config, ConfigError, _key_name, build_dataclass, read_yaml_file, replace as cfg_replace, resolve_config,
                             rule_field as _f)


@dataclass(frozen=True)
class CriticStageConfig:
    """Stage 1, the critic TD (``train.critic``; learn/stage_critic.py)."""

    dtype: str = _f("float32", choices=("float32", "float64"))
    updates: int = _f(20, ge=0)
    batch: int = _f(4096, ge=1)  # slots (scenes) per update
    window: int = _f(1, ge=1)  # closed-loop steps per slot per update (transitions = batch * window)
    inner_steps: int = _f(8, ge=1)  # optax steps per batch of transitions
    lr: float = _f(0.05, gt=0.0)
    target_tau: float = _f(0.2, gt=0.0, le=1.0)  # Polyak rate of the target critic (1 = no target network)


@dataclass(frozen=True)
class RBFStageConfig:
    """Stage 2, the risk map through the QP (``train.rbf``; learn/stage_rbf.py)."""

    dtype: str = _f("float64", choices=("float32", "float64"))
    updates: int = _f(30, ge=0)
    batch: int = _f(16, ge=1)
    window: int = _f(4, ge=1)
    lr: float = _f(0.02, gt=0.0)  # weights and bias
    shape_lr: float = _f(0.002, gt=0.0)  # centres and log-widths (the map is far more sensitive to them)
    learn_centres: bool = True
    learn_widths: bool = True


@dataclass(frozen=True)
class ContextStageConfig:
    """The context map (D10-D11) by gradients through windows of the closed loop (``train.context``;
    learn/stage_context.py): the second training signal beside the evolution strategy (learn/es.py)."""

    dtype: str = _f("float64", choices=("float32", "float64"))
    updates: int = _f(40, ge=0)
    batch: int = _f(32, ge=1)  # slots per update
    window: int = _f(8, ge=1)  # closed-loop steps per slot, differentiated through
    lr: float = _f(0.05, gt=0.0)  # Adam on the logits' parameters
    schedules: tuple[str, ...] = _f(_context.SCHEDULES)  # the schedules (columns) learned; the others stay where they start
    features: tuple[str, ...] = _f(_context.FEATURES)  # the rows of the affine part A learned
    learn_bias: bool = True  # the bias b of the learned schedules (false: o = A^T c alone moves, so c = 0 keeps the default)
    learn_weights: bool = False  # the RBF weights W of the learned schedules

    def _check(self, path: str) -> None:
        for key, names, known in (("schedules", self.schedules, _context.SCHEDULES), ("features", self.features, _context.FEATURES)):
            if not names or len(set(names)) != len(names) or any(x not in known for x in names):
                raise ConfigError(f"{path}.{key}", list(names), f"a non-empty list of distinct names among {', '.join(known)}")


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (the ``train:`` section of a ``configs/train_*.yaml``): what every stage
    shares, and one section per stage (``critic``, ``rbf``, ``context``), read by the strict config loader
    (``config.build_dataclass``: an unknown key or a value against its rule is a one-line
    :class:`ConfigError` naming ``train.<section>.<key>``)."""

    # critic: stage 1 only; both: stage 1 then 2; context: the context map by gradients (learn/stage_context.py)
    mode: str = _f("both", choices=("critic", "both", "context"))
    seed: int = 0  # update keys
    train_seed: int = 1  # training scenes
    val_seed: int = 2  # validation scenes (must differ from train_seed)
    collect_scenes: int = _f(256, ge=1)  # training scenes rolled out to fill the start buffer
    collect_steps: int = _f(240, ge=1)
    collect_stride: int = _f(8, ge=1)
    val_scenes: int = _f(32, ge=1)
    val_batch: int = _f(64, ge=1)  # validation windows (from the validation buffer)
    val_window: int = _f(8, ge=1)
    val_every: int = _f(5, ge=1)
    grad_clip: float = _f(1.0, gt=0.0)  # global-norm clip of every stage's gradient
    # the closed-loop objective J (the risk-map stage's loss, every validation's figure)
    w_track: float = _f(1.0, ge=0.0)
    w_clearance: float = _f(100.0, ge=0.0)
    w_fov: float = _f(10.0, ge=0.0)
    w_effort: float = _f(0.1, ge=0.0)
    clearance_margin: float = _f(0.15, ge=0.0)  # m
    # checkpoints
    checkpoint_every: int = _f(5, ge=1)
    keep: int = _f(3, ge=1)
    critic: CriticStageConfig = CriticStageConfig()
    rbf: RBFStageConfig = RBFStageConfig()
    context: ContextStageConfig = ContextStageConfig()

    def _check(self, path: str) -> None:
        if self.train_seed == self.val_seed:
            raise ConfigError(f"{path}.val_seed", self.val_seed,
                              f"must differ from {path}.train_seed ({self.train_seed}): validation scenes come from a disjoint seed")
        if self.collect_stride > self.collect_steps:
            raise ConfigError(f"{path}.collect_stride", self.collect_stride, f"must be <= {path}.collect_steps ({self.collect_steps})")

    def check(self) -> None:
        """Every rule, as the loader applies them (for settings built in code, e.g. by ``dataclasses.replace``)."""
        build_dataclass(type(self), dataclasses.asdict(self), "train")

    def stage_dtype(self, stage: str):
        """A stage's float dtype: its section's ``dtype``."""
        return jnp.float64 if getattr(self, stage).dtype == "float64" else jnp.float32

    def stage_updates(self, stage: str) -> int:
        """A stage's number of updates: its section's ``updates``."""
        return int(getattr(self, stage).updates)

    def stages(self) -> tuple[str, ...]:
        return {"critic": ("critic",), "both": ("critic", "rbf"), "context": ("context",)}[self.mode]


# the flat keys of the training files before the sections (2026-12-24): refused with where they went
_MOVED = {**{f"critic_{k}": f"critic.{k}" for k in ("dtype", "updates", "batch", "window", "inner_steps", "lr")},
          "target_tau": "critic.target_tau",
          **{f"rbf_{k}": f"rbf.{k}" for k in ("dtype", "updates", "batch", "window", "lr", "shape_lr")},
          "learn_centres": "rbf.learn_centres", "learn_widths": "rbf.learn_widths"}


def nest_flat_keys(data: dict) -> dict:
    """``data`` with the flat stage keys of older runs (``critic_batch``, ...) moved into their
    sections (what ``load_run_config`` reads from an older run's run.json)."""
    out = {k: v for k, v in data.items() if k not in _MOVED}
    for k, v in data.items():
        if k in _MOVED:
            sec, name = _MOVED[k].split(".")
            out.setdefault(sec, {})[name] = v
    return out


def train_config_from_dict(data: Any) -> TrainConfig:
    """The validated :class:`TrainConfig` of a ``train:`` mapping (None: every default)."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("train", data, "must be a mapping")
    for k in data:
        if k in _MOVED:
            raise ConfigError(f"train.{k}", data[k], f"moved to train.{_MOVED[k]} (one section per stage)")
    return build_dataclass(TrainConfig, data, "train")


def set_dotted(d: dict, key: str, value) -> dict:
    """``d`` with ``value`` at the dotted ``key`` (``"critic.lr"`` -> ``d["critic"]["lr"]``; a copy)."""
    head, _, rest = key.partition(".")
    out = dict(d)
    if not rest:
        out[head] = value
        return out
    inner = out.get(head)
    if inner is not None and not isinstance(inner, dict):
        raise ConfigError(f"train.{head}", inner, f"a section (a mapping), so train.{key} cannot be set")
    out[head] = set_dotted(inner or {}, rest, value)
    return out


def load_train_config(path: str | Path, sets=None) -> tuple[Config, TrainConfig, dict]:
    """``(cfg, train_cfg, raw)`` from a training YAML: ``base`` (a config name or path, relative to
    the file), optional ``overrides`` (``{"dotted.key": value}``) and ``train`` (:class:`TrainConfig`).
    ``sets`` (``--set KEY=VALUE`` strings) are applied after the file: a key under ``train.`` sets
    that setting (``--set train.critic.lr=0.1``), any other key the covg config
    (``--set faults.pixel_noise_std=1``); the same strict checks as the file's."""
    from covg_jax.config import parse_sets

    parsed = parse_sets(sets)
    p = Path(path)
    if not p.exists():
        raise ConfigError("CONFIG", str(path), "training config file not found")
    raw = read_yaml_file(p, "CONFIG")
    if not isinstance(raw, dict):
        raise ConfigError("CONFIG", str(path), "must be a mapping with base / overrides / train")
    unknown = set(raw) - {"base", "overrides", "train"}
    if unknown:
        k = sorted(unknown, key=repr)[0]  # keys may be of mixed types (None, 1, "x")
        raise ConfigError(_key_name(k), raw[k], "unknown key in a training config; known: ['base', 'overrides', 'train']")
    base = raw.get("base", "paper_sim")
    if not isinstance(base, str):
        raise ConfigError("base", base, "must be a config name or path")
    base_path = (p.parent / base) if base.endswith((".yaml", ".yml")) and not Path(base).is_absolute() else base
    cfg = resolve_config(base_path)
    ov = raw.get("overrides") or {}
    if not isinstance(ov, dict):
        raise ConfigError("overrides", ov, "must be a mapping of dotted keys to values")
    for k in ov:
        if not isinstance(k, str):
            raise ConfigError(f"overrides.{k!r}", ov[k], "an override key is a dotted config path (a string)")
    train_raw = raw.get("train")
    train_sets = {k[len("train."):]: v for k, v in parsed.items() if k.startswith("train.")}
    ov = {**ov, **{k: v for k, v in parsed.items() if not k.startswith("train.")}}
    if train_sets and train_raw is not None and not isinstance(train_raw, dict):
        raise ConfigError("train", train_raw, "must be a mapping")
    for k, v in train_sets.items():
        train_raw = set_dotted(train_raw or {}, k, v)
    if ov:
        cfg = cfg_replace(cfg, **ov)
    tc = train_config_from_dict(train_raw)
    out = {"base": base, "overrides": ov, "train": dataclasses.asdict(tc)}
    return cfg, tc, (dict(out, set=list(sets)) if sets else out)
