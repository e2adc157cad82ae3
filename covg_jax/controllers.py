"""Controllers selectable by name (``--controller NAME``, ``controller.name`` in a config).

CoVG-MPC and its ablations share one step function (``controller.step``); an ablation is a
config change, so every method runs through the same harness:

* ``covg_mpc``: the full method;
* ``covg_no_projection``: W_eff with alpha = 1 (no task projection, eq. 25);
* ``covg_no_vicg``: no VICG heading term (Q_theta = 0, eq. 42);
* ``covg_no_adp``: fixed terminal matrix (no RBF blend, no TD, eq. 44-47).
"""

from __future__ import annotations

from .config import Config, ConfigError, replace

_ABLATIONS = {
    "covg_mpc": {},
    "covg_no_projection": {"controller.alpha": 1.0},
    "covg_no_vicg": {"controller.q_theta": 0.0},
    "covg_no_adp": {"controller.adp.enabled": False},
}

NAMES = tuple(_ABLATIONS)


def configure(cfg: Config, name: str | None = None) -> Config:
    """The config that runs controller ``name`` (default: ``cfg.controller.name``)."""
    name = name or cfg.controller.name
    if name not in _ABLATIONS:
        raise ConfigError("controller.name", name, f"unknown controller; choose from {list(NAMES)}")
    cfg = replace(cfg, **_ABLATIONS[name]) if _ABLATIONS[name] else cfg
    return replace(cfg, **{"controller.name": name})
