"""Simulation: episodes (``episode``: sense, plant, events, rollout, batched runs), fault injection,
random scenes, sweeps, scoring against the oracle, figures and bag recording.

``covg_jax.sim.rollout`` and the other names of ``covg_jax.sim.episode`` still resolve here (the
flat ``covg_jax.sim`` module before the package layout), with a DeprecationWarning."""


def __getattr__(name):
    import importlib
    import warnings

    if name.startswith("__"):
        raise AttributeError(name)
    episode = importlib.import_module("covg_jax.sim.episode")
    if hasattr(episode, name):
        warnings.warn(f"covg_jax.sim.{name} moved to covg_jax.sim.episode.{name}", DeprecationWarning, stacklevel=2)
        return getattr(episode, name)
    raise AttributeError(f"module 'covg_jax.sim' has no attribute {name!r}")
