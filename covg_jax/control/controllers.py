"""Controllers selectable by name (``--controller NAME``, ``controller.name`` in a config).

Every controller has the step interface of ``controller.step``::

    state = init(cfg, params, obs, dtype)
    u, state', info = step(cfg, params, state, obs, s_star, Z_star)     # info: controller.StepInfo

so the same harness (``sim``, ``sweep``, ``reproduce``) runs every method. A name is a policy plus
config overrides:

* ``covg_mpc``: CoVG-MPC, the default: paper A's QP-MPC with the goal-directed guidance of
  ``goal.py`` / ``guidance.py`` in place of VICG (docs/controller.md);
* ``covg_mpc_paper``: paper A's method as printed (VICG heading, eq. 26-36; ``guidance.mode: vicg``);
* ``covg_no_projection``: W_eff with alpha = 1 (no task projection, eq. 25);
* ``covg_no_vicg``: no VICG heading term (Q_theta = 0, eq. 42);
* ``covg_no_adp``: fixed terminal matrix (no RBF blend, no TD, eq. 44-47);
* ``ibvs``: classical IBVS with the constant desired depth Z* (``baselines/ibvs.py``);
* ``ibvs_depth_est``: classical IBVS with the online depth estimate;
* ``ppc_ibvs``: vision-centric prescribed-performance IBVS, paper A ref. [21] (``baselines/ppc.py``);
* ``mpc_hc``: MPC with hard non-convex obstacle constraints by SQP (``baselines/mpc_hc.py``):
  CoVG-MPC's weights without VICG (Q_theta = 0), corridor rows and ADP.
"""

from __future__ import annotations

from collections.abc import Callable

from covg_jax.config import Config, ConfigError, replace


from covg_jax.names import METHODS, NAMES, Method  # noqa: E402,F401  (registered below the config)
BASELINES = ("ibvs", "ibvs_depth_est", "ppc_ibvs", "mpc_hc", "mppi")
REFERENCES = ("oracle",)
ABLATIONS = ("covg_no_projection", "covg_no_vicg", "covg_no_adp")


def method(name: str) -> Method:
    if name not in METHODS:
        raise ConfigError("controller.name", name, f"unknown controller; choose from {list(NAMES)}")
    return METHODS[name]


def label(name: str) -> str:
    return method(name).label or name


def configure(cfg: Config, name: str | None = None) -> Config:
    """The config that runs controller ``name`` (default: ``cfg.controller.name``)."""
    name = name or cfg.controller.name
    m = method(name)
    over = dict(m.overrides)
    over["controller.name"] = name
    return replace(cfg, **over)


def privileged(cfg: Config) -> bool:
    """Whether the controller ``cfg.controller.name`` is told the scene (its init takes ``scene=``)."""
    return method(cfg.controller.name).privileged


def policy(cfg: Config) -> tuple[Callable, Callable]:
    """``(init, step)`` of the controller ``cfg.controller.name`` (configure the config first)."""
    kind = method(cfg.controller.name).policy
    if kind == "covg":
        from covg_jax.control import controller as ctl

        return ctl.init_state, ctl.step
    if kind == "ibvs":
        from covg_jax.control.baselines import ibvs as mod
    elif kind == "ppc":
        from covg_jax.control.baselines import ppc as mod
    elif kind == "oracle":
        from covg_jax.control.baselines import oracle as mod
    elif kind == "mppi":
        from covg_jax.control.baselines import mppi as mod
    else:
        from covg_jax.control.baselines import mpc_hc as mod
    return mod.init, mod.step
