"""Training settings: the ``train:`` section of a ``configs/train_*.yaml`` (:class:`TrainConfig`) and
the training file's loader (``base`` / ``overrides`` / ``train``), strict: an unknown key or a bad
value is a one-line :class:`ConfigError` naming it."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax.numpy as jnp

from covg_jax.config import Config, ConfigError, _key_name, read_yaml_file, replace as cfg_replace, resolve_config


@dataclass(frozen=True)
class TrainConfig:
    """Training settings (the ``train:`` section of a ``configs/train_*.yaml``)."""

    mode: str = "both"  # critic | both
    seed: int = 0  # update keys
    train_seed: int = 1  # training scenes
    val_seed: int = 2  # validation scenes (must differ from train_seed)
    collect_scenes: int = 256  # training scenes rolled out to fill the start buffer
    collect_steps: int = 240
    collect_stride: int = 8
    val_scenes: int = 32
    val_batch: int = 64  # validation windows (from the validation buffer)
    val_window: int = 8
    val_every: int = 5
    # stage 1: critic TD (float32 by default)
    critic_dtype: str = "float32"
    critic_updates: int = 20
    critic_batch: int = 4096  # slots (scenes) per update
    critic_window: int = 1  # closed-loop steps per slot per update (transitions = batch * window)
    critic_inner_steps: int = 8  # optax steps per batch of transitions
    critic_lr: float = 0.05
    target_tau: float = 0.2  # Polyak rate of the target critic (1 = no target network)
    # stage 2: risk map through the QP (float64 by default)
    rbf_dtype: str = "float64"
    rbf_updates: int = 30
    rbf_batch: int = 16
    rbf_window: int = 4
    rbf_lr: float = 0.02  # weights and bias
    rbf_shape_lr: float = 0.002  # centres and log-widths (the map is far more sensitive to them)
    learn_centres: bool = True
    learn_widths: bool = True
    grad_clip: float = 1.0
    w_track: float = 1.0
    w_clearance: float = 100.0
    w_fov: float = 10.0
    w_effort: float = 0.1
    clearance_margin: float = 0.15  # m
    # checkpoints
    checkpoint_every: int = 5
    keep: int = 3

    def check(self) -> None:
        def bad(name, why):
            raise ConfigError(f"train.{name}", getattr(self, name), why)

        if self.mode not in ("critic", "both"):
            bad("mode", "must be one of ['critic', 'both']")
        if self.train_seed == self.val_seed:
            bad("val_seed", f"must differ from train.train_seed ({self.train_seed}): validation scenes come from a disjoint seed")
        for n in ("critic_dtype", "rbf_dtype"):
            if getattr(self, n) not in ("float32", "float64"):
                bad(n, "must be 'float32' or 'float64'")
        for n in ("collect_scenes", "collect_steps", "collect_stride", "val_scenes", "val_batch", "val_window", "val_every",
                  "critic_batch", "critic_window", "critic_inner_steps", "rbf_batch", "rbf_window", "checkpoint_every", "keep"):
            if getattr(self, n) < 1:
                bad(n, "must be >= 1")
        for n in ("critic_updates", "rbf_updates"):
            if getattr(self, n) < 0:
                bad(n, "must be >= 0")
        if self.collect_stride > self.collect_steps:
            bad("collect_stride", f"must be <= train.collect_steps ({self.collect_steps})")
        for n in ("critic_lr", "rbf_lr", "rbf_shape_lr", "grad_clip"):
            if not getattr(self, n) > 0:
                bad(n, "must be > 0")
        for n in ("critic_lr", "rbf_lr", "rbf_shape_lr"):
            if not math.isfinite(getattr(self, n)):
                bad(n, "must be finite")
        if not 0 < self.target_tau <= 1:
            bad("target_tau", "must be in (0, 1]")
        for n in ("w_track", "w_clearance", "w_fov", "w_effort", "clearance_margin"):
            if getattr(self, n) < 0 or not math.isfinite(getattr(self, n)):
                bad(n, "must be finite and >= 0")

    def stage_dtype(self, stage: str):
        """A stage's float dtype: its ``<stage>_dtype`` setting."""
        return jnp.float64 if getattr(self, f"{stage}_dtype") == "float64" else jnp.float32

    def stage_updates(self, stage: str) -> int:
        """A stage's number of updates: its ``<stage>_updates`` setting."""
        return int(getattr(self, f"{stage}_updates"))

    def stages(self) -> tuple[str, ...]:
        return ("critic",) if self.mode == "critic" else ("critic", "rbf")


def train_config_from_dict(data: Any) -> TrainConfig:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("train", data, "must be a mapping")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    kw = {}
    for k, v in data.items():
        if k not in fields:
            raise ConfigError(f"train.{_key_name(k)}", v, f"unknown key; known: {sorted(fields)}")
        default = fields[k].default
        if isinstance(default, bool):
            if not isinstance(v, bool):
                raise ConfigError(f"train.{k}", v, "must be true or false")
        elif isinstance(default, int):
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"train.{k}", v, "must be an integer")
            if not -(2**63) <= v < 2**63:  # seeds become PRNG keys, counts array sizes
                raise ConfigError(f"train.{k}", v, "integer out of the 64-bit range")
        elif isinstance(default, float):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"train.{k}", v, "must be a number")
            try:
                v = float(v)
            except OverflowError:  # float(10**400)
                raise ConfigError(f"train.{k}", v, "must be a finite number") from None
        elif isinstance(default, str) and not isinstance(v, str):
            raise ConfigError(f"train.{k}", v, "must be a string")
        kw[k] = v
    tc = TrainConfig(**kw)
    tc.check()
    return tc


def load_train_config(path: str | Path) -> tuple[Config, TrainConfig, dict]:
    """``(cfg, train_cfg, raw)`` from a training YAML: ``base`` (a config name or path, relative to
    the file), optional ``overrides`` (``{"dotted.key": value}``) and ``train`` (:class:`TrainConfig`)."""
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
    if ov:
        cfg = cfg_replace(cfg, **ov)
    tc = train_config_from_dict(raw.get("train"))
    return cfg, tc, {"base": base, "overrides": ov, "train": dataclasses.asdict(tc)}
