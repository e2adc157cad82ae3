"""The training stages a run can have, in the order a run takes them (``train.mode``). A new
stage is one file building a ``learn.stage.Stage``, listed here (no existing stage's file changes)."""

from __future__ import annotations

from covg_jax.learn import stage_context, stage_critic, stage_rbf
from covg_jax.learn.stage import Stage

STAGES: dict[str, Stage] = {s.name: s for s in (stage_critic.STAGE, stage_rbf.STAGE, stage_context.STAGE)}
ORDER = tuple(STAGES)  # a stage's index here folds its PRNG key out of train.seed


def get(name: str) -> Stage:
    if name not in STAGES:
        raise KeyError(f"unknown training stage {name!r}; known: {list(STAGES)}")
    return STAGES[name]
