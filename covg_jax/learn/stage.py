"""The training-stage protocol: what the run loop (learn/train.py) needs of a stage.

A stage is one file that builds a :class:`Stage` (learn/stage_critic.py, learn/stage_rbf.py,
learn/stage_context.py) and is listed in learn/stages.py; the loop, the start buffers, validation, checkpoints (and their
resume), the history and the curves are shared, so a new training signal touches no existing
stage. Its learner state is a pytree dict with at least ``step`` (int32 updates done), ``key``
(the PRNG key of the next update) and ``params`` (the controller's ``ControllerParams`` in the
stage's dtype), plus what the stage keeps (``opt_state``, a target network); it is what the
checkpoints hold, by name (``['params']...``: how ``train.final_params`` reads a run)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp


def grad_norm(tree) -> jax.Array:
    """The global 2-norm of a gradient pytree, for every stage's ``grad_norm`` metric (optax's own
    helper is deprecated under a different name in each of its recent versions)."""
    return jnp.sqrt(sum(jnp.sum(jnp.square(a)) for a in jax.tree_util.tree_leaves(tree)))


@dataclass(frozen=True)
class Stage:
    name: str  # the stage's folder under --out and its history / curves names
    loss_title: str  # what its training loss is (the curves' title)
    # (cfg, tc, params in the stage's dtype, key) -> the learner state at update 0
    init: Callable[..., dict]
    # (cfg, tc) -> the jitted update (state, train buffer) -> (state, metrics); metrics has "loss"
    update_fn: Callable[..., Callable]

    def dtype(self, tc) -> Any:
        """The stage's float dtype (``train.<name>_dtype``)."""
        return tc.stage_dtype(self.name)

    def updates(self, tc) -> int:
        """The number of updates (``train.<name>_updates``)."""
        return tc.stage_updates(self.name)
