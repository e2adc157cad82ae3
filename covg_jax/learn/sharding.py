"""Data parallelism of the training windows: slots (scenes, windows) split over the devices of
every process (``shard_map``), padded with dead slots to a multiple of the device count."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from covg_jax.sim import episode as sim


def map_in_batches(f, xs, batch: int):
    """``f`` over the leading axis of ``xs``: ``lax.map`` in vmapped batches of ``batch`` (at most the length)."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    return jax.lax.map(f, xs, batch_size=max(1, min(batch, n)))


AXIS = "scenes"


def _pspec(*names):
    return jax.sharding.PartitionSpec(*names)


def padded(n: int, devices: int) -> int:
    """``n`` rounded up to a multiple of ``devices`` (each device gets the same number of slots)."""
    return -(-n // devices) * devices


def pad_dead(tree, alive: Array, n: int):
    """``tree`` padded to ``n`` entries by repeating the last one, and ``alive`` False on the
    padding: a dead slot is frozen and inactive (no cost, no transition, no gradient)."""
    m = alive.shape[0]
    return sim.pad_to(tree, n), jnp.concatenate([alive, jnp.zeros((n - m,), bool)])


def over_slots(local, mesh):
    """``local(replicated, per_slot)`` run on every device of ``mesh`` with its share of the
    leading axis of ``per_slot`` (``shard_map``; the size must divide by ``mesh.size``); the
    outputs are split the same way. Reverse-mode derivatives with respect to ``replicated`` are
    summed over the devices by the transpose of ``shard_map`` (a ``psum`` over the mesh).
    ``check_vma=False``: the controller's ``lax.cond`` branches mix replicated and per-slot
    values, which the varying-axes check rejects; the gradients are checked against one device
    (tests/test_distributed_train.py)."""
    return jax.shard_map(local, mesh=mesh, in_specs=(_pspec(), _pspec(AXIS)), out_specs=_pspec(AXIS), check_vma=False)


def sharded_map(f, mesh, replicated, per_slot, batch: int):
    """``f(replicated, one_slot)`` over the slots, split over ``mesh`` (:func:`over_slots`), on
    each device a ``lax.map`` of ``batch`` slots at a time."""
    return over_slots(lambda rep, xs: map_in_batches(lambda x: f(rep, x), xs, batch), mesh)(replicated, per_slot)
