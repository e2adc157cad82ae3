"""The start buffers of a run: training and validation carries collected once from rollouts of
disjoint scene seeds, saved to ``out/buffers`` (orbax, hash-checked) and reloaded by a resume."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from covg_jax.config import Config, ConfigError, config_to_dict
from covg_jax.control import controller as ctl
from covg_jax.learn.checkpoint import Checkpointer, CheckpointError
from covg_jax.learn.rollout import Slot, collect_buffer, initial_slots
from covg_jax.learn.settings import TrainConfig
from covg_jax.model.scene import Scene
from covg_jax.sim.sweep import make_scenes


def cast_floats(tree, dtype):
    """Cast the floating leaves of a pytree to ``dtype`` (integer and bool leaves unchanged)."""
    return jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def cast_params(params, dtype):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)


def _scenes(cfg: Config, n: int, seed: int, dtype) -> Scene:
    sc = make_scenes(cfg, n, seed, False, dtype)
    valid = np.asarray(sc.valid, bool)
    if not valid.any():
        raise ConfigError("scene.random", seed, "the scene sampler gave no valid scene")
    return jax.tree_util.tree_map(lambda a: a[np.flatnonzero(valid)], sc)


def build_buffers(cfg: Config, tc: TrainConfig, dtype, params0) -> tuple[Slot, Slot]:
    """Training and validation start buffers (disjoint scene seeds), from ``params0`` rollouts."""
    tr_scenes = _scenes(cfg, tc.collect_scenes, tc.train_seed, dtype)
    va_scenes = _scenes(cfg, tc.val_scenes, tc.val_seed, dtype)
    p0 = cast_params(params0, dtype)
    train_buf = collect_buffer(cfg, tc, p0, tr_scenes, jax.random.PRNGKey(tc.train_seed))
    val_buf = collect_buffer(cfg, tc, p0, va_scenes, jax.random.PRNGKey(tc.val_seed))
    return train_buf, val_buf


def _buffer_template(cfg: Config, tc: TrainConfig, dtype) -> Slot:
    """A one-entry buffer with the structure and dtypes of a real one (for restoring it)."""
    from covg_jax.model.scene import scene_from_config

    sc = jax.tree_util.tree_map(lambda a: a[None], scene_from_config(cfg, dtype))
    # shapes only: evaluated abstractly, so a resume does not run the slot setup op by op (300 tiny
    # eager compilations, ~20 s on 2 cores)
    shapes = jax.eval_shape(lambda s, k: initial_slots(cfg, ctl.init_params(cfg, dtype), s, k), sc, jax.random.PRNGKey(0))
    return jax.tree_util.tree_map(lambda a: np.zeros(a.shape, a.dtype), shapes)


def cached_buffers(cfg: Config, tc: TrainConfig, out: Path) -> tuple[Slot, Slot]:
    """The start buffers of a run, collected in the first stage's dtype and saved to
    ``out/buffers`` (orbax, hash-checked) so a resume does not collect them again; reused only
    when the config and the collection settings (seeds, scene counts, steps, stride, dtype) match."""
    import hashlib
    import warnings

    dtype = tc.stage_dtype(tc.stages()[0])
    what = {"config": config_to_dict(cfg), "dtype": jnp.dtype(dtype).name, **{k: getattr(tc, k) for k in (
        "train_seed", "val_seed", "collect_scenes", "collect_steps", "collect_stride", "val_scenes")}}
    key = hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()
    ck = Checkpointer(out / "buffers", keep=1)
    try:
        if ck.scan()[0]:
            t = _buffer_template(cfg, tc, dtype)
            try:
                _, b, meta = ck.restore_latest({"train": t, "val": t}, exact_shapes=False)
                if meta.get("extra", {}).get("key") == key:
                    return jax.tree_util.tree_map(jnp.asarray, b["train"]), jax.tree_util.tree_map(jnp.asarray, b["val"])
                warnings.warn(f"{out / 'buffers'}: start buffers of other collection settings; collecting them again", stacklevel=2)
            except CheckpointError as exc:
                warnings.warn(f"{exc}; collecting the start buffers again", stacklevel=2)
        tb, vb = build_buffers(cfg, tc, dtype, ctl.init_params(cfg, dtype))
        ck.save(0, {"train": tb, "val": vb}, extra={"kind": "start buffers", "key": key})
        return tb, vb
    finally:
        ck.close()
