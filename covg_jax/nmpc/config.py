"""Paper B configuration: frozen dataclasses loaded from YAML with strict validation (the loader of
``covg_jax.config``: same field rules, same errors).

`load_paper_b(path)` raises `covg_jax.config.ConfigError(path, value, reason)` naming the dotted
field (``nmpc.horizon``) and the offending value for an unknown key, a missing value, a wrong type
or length, or an out-of-range number.  The YAML marks each value "paper" (printed in paper B) or
"ours" (a choice the paper leaves open, see docs/paper_b.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


from covg_jax.config import ConfigError, build_dataclass, config_to_dict, read_yaml_file, rule_field as _f


@dataclass(frozen=True)
class ModelConfig:
    """eq. B1-B6 and the simulation scene of paper B's Section IV."""

    dt: float = _f(gt=0.0)
    lam: float = _f(gt=0.0)
    z_star: float = _f(gt=0.0)
    target_edge: float = _f(gt=0.0)
    s_star: tuple[float, ...] = _f(length=8)
    s_init: tuple[float, ...] = _f(length=8)
    paper_initial_pose: tuple[float, ...] = _f(length=6)
    depth_range: tuple[float, ...] = _f(length=2)

    def _check(self, path):
        lo, hi = self.depth_range
        if not 0.0 < lo < self.z_star < hi:
            raise ConfigError(f"{path}.depth_range", self.depth_range, "must satisfy 0 < lo < z_star < hi")


@dataclass(frozen=True)
class LimitsConfig:
    """Input bounds (eq. B9) and the image box (eq. B8, B19)."""

    T_max: tuple[float, ...] = _f(length=3)
    w_max: tuple[float, ...] = _f(length=3)
    u_box: tuple[float, ...] = _f(length=2)
    v_box: tuple[float, ...] = _f(length=2)

    def _check(self, path):
        for name in ("T_max", "w_max"):
            for i, x in enumerate(getattr(self, name)):
                if not x > 0:
                    raise ConfigError(f"{path}.{name}[{i}]", x, "must be > 0")
        for name in ("u_box", "v_box"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise ConfigError(f"{path}.{name}", getattr(self, name), "needs lower < upper")


@dataclass(frozen=True)
class NMPCConfig:
    """eq. B12a-d, the terminal set (Assumptions 1-4) and the SCP/QP settings."""

    horizon: int = _f(ge=1)
    q: float = _f(gt=0.0)
    r: float = _f(gt=0.0)
    p: float = _f(gt=0.0)
    eps0: float = _f(gt=0.0)
    alpha_eps_f: float = _f(ge=0.0)
    terminal_circle: float = _f(gt=0.0)
    tightening_cf: str = _f(choices=("numerical", "implied", "printed", "formula", "none"))
    tightening_xi: float = _f(ge=0.0)
    slack_weight: float = _f(gt=0.0)
    slack_quad: float = _f(gt=0.0)
    scp_iters: int = _f(ge=1)
    trust_region: float = _f(gt=0.0)
    qp_max_iter: int = _f(ge=1)
    qp_polish: bool = _f()


@dataclass(frozen=True)
class BoundConfig:
    """Numbers printed in paper B for the bound of eq. B17, and the numerical C_f estimate."""

    cf_printed: float = _f(gt=0.0)
    xi_printed: float = _f(gt=0.0)
    cf_samples: int = _f(ge=16)
    cf_ascent_starts: int = _f(ge=1)
    cf_ascent_steps: int = _f(ge=0)
    seed: int = _f(ge=0)


@dataclass(frozen=True)
class LevelConfig:
    name: str = _f()
    xi: float = _f(ge=0.0)
    z_model: str = _f(choices=("constant", "known"))


@dataclass(frozen=True)
class ExperimentConfig:
    """Closed-loop runs: the paper's four disturbance levels and our Monte-Carlo sweep."""

    steps: int = _f(ge=2)
    stay_window: int = _f(ge=1)
    disturbance: str = _f(choices=("twist", "features"))
    levels: tuple[LevelConfig, ...] = _f()
    mc_ratios: tuple[float, ...] = _f()
    mc_z_model: str = _f(choices=("constant", "known"))
    mc_runs: int = _f(ge=1)
    mc_batch: int = _f(ge=1)
    mc_start: str = _f(choices=("desired", "initial"))
    mc_steps: int = _f(ge=2)
    mc_window: int = _f(ge=1)
    mc_dtype: str = _f(choices=("float32", "float64"))
    mc_scp_iters: int = _f(ge=1)
    mc_qp_max_iter: int = _f(ge=1)
    ibvs_gain: float = _f(gt=0.0)
    ibvs_steps: int = _f(ge=2)
    seed: int = _f(ge=0)

    def _check(self, path):
        if self.stay_window >= self.steps:
            raise ConfigError(f"{path}.stay_window", self.stay_window, f"must be < steps ({self.steps})")
        if self.mc_window >= self.mc_steps:
            raise ConfigError(f"{path}.mc_window", self.mc_window, f"must be < mc_steps ({self.mc_steps})")
        if len(self.levels) == 0:
            raise ConfigError(f"{path}.levels", self.levels, "needs at least one level")
        if len(self.mc_ratios) == 0:
            raise ConfigError(f"{path}.mc_ratios", self.mc_ratios, "needs at least one ratio")
        for i, r in enumerate(self.mc_ratios):
            if not (isinstance(r, (int, float)) and r >= 0):
                raise ConfigError(f"{path}.mc_ratios[{i}]", r, "must be a number >= 0")


@dataclass(frozen=True)
class PaperBConfig:
    model: ModelConfig
    limits: LimitsConfig
    nmpc: NMPCConfig
    bound: BoundConfig
    experiment: ExperimentConfig

    def _check(self, path):
        lo_u, hi_u = self.limits.u_box
        lo_v, hi_v = self.limits.v_box
        for name in ("s_star", "s_init"):
            s = getattr(self.model, name)
            for i, x in enumerate(s):
                lo, hi = (lo_u, hi_u) if i % 2 == 0 else (lo_v, hi_v)
                if not lo <= x <= hi:
                    raise ConfigError(f"model.{name}[{i}]", x, f"outside the image box [{lo}, {hi}]")


def config_from_dict(data: dict) -> PaperBConfig:
    if not isinstance(data, dict):
        raise ConfigError("<root>", data, "a paper B config must be a YAML mapping")
    return build_dataclass(PaperBConfig, data, "")


def default_config_path() -> Path:
    return Path(__file__).resolve().parents[2] / "configs" / "paper_b.yaml"


def load_paper_b(name_or_path: str | Path | None = None) -> PaperBConfig:
    """Load the paper B config from a YAML path, or the built-in one (``None`` or ``"paper_b"``)."""
    if name_or_path is None or str(name_or_path) == "paper_b":
        p = default_config_path()
    else:
        p = Path(name_or_path)
    if not p.exists():
        raise ConfigError("config", str(name_or_path), "no such file (expected a YAML path or 'paper_b')")
    return config_from_dict(read_yaml_file(p, "config"))


def replace(cfg: PaperBConfig, **dotted) -> PaperBConfig:
    """Copy of cfg with ``section.field=value`` overrides (re-validated through the loader)."""
    d = config_to_dict(cfg)
    for k, v in dotted.items():
        sec, _, name = k.partition(".")
        if sec not in d or name not in d[sec]:
            raise ConfigError(k, v, "unknown field")
        d[sec][name] = v
    return config_from_dict(d)
