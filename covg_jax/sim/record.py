"""Simulated episodes recorded as ROS 2 bags (``covg sweep --bag-episodes``; the format: ``covg_jax.bag``)."""

from __future__ import annotations

from pathlib import Path

import jax

from covg_jax.bag import write_episode_bag
from covg_jax.sim import episode as sim


def record_episodes(root: str | Path, cfg, scenes, keys, params, names=None, trajs=None) -> list[Path]:
    """Write each scene's episode as ``root/<name>`` (default ``episode_000``, ...); returns the
    bag paths. ``trajs``: the episodes' trajectories (stacked, e.g. a sweep's own through
    ``sim.run_batch``'s ``on_chunk``); None rolls each scene out (``sim.rollout``)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    n = int(keys.shape[0])
    if trajs is None:
        trajs, _ = jax.vmap(lambda s, k: sim.rollout(cfg, params, s, k))(scenes, keys)
    obs = jax.vmap(lambda s, k, tr: sim.episode_observations(cfg, s, k, tr))(scenes, keys, trajs)
    out = []
    for i in range(n):
        pick = lambda tree: jax.tree_util.tree_map(lambda a: a[i], tree)  # noqa: E731
        p = root / (names[i] if names else f"episode_{i:03d}")
        write_episode_bag(p, cfg, pick(scenes), pick(trajs), pick(obs), {"scene_index": i})
        out.append(p)
    return out
