"""A pytree of arrays kept as one flat buffer per dtype (issue 29: the deployed step's latency).

A jitted call pays per output buffer (a copy thunk, an allocation and a Python array object: about
7 us each on these CPUs), so a step that returns the controller state's ~40 leaves, the command
and its diagnostics spends ~0.3 ms returning them. The deployed step (``deploy/online.py``, the
serialized function of a bundle) carries the state packed instead: ``Layout.pack`` puts every
leaf of a template tree into the buffer of its dtype (row-major, in leaf order), ``unpack`` cuts
them out again (inside a jitted function both are free: static slices and reshapes), and the host
side reads a packed tree through numpy views (``unpack_host``) without a device call.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@dataclass(frozen=True)
class Layout:
    """Where each leaf of a tree of fixed structure, shapes and dtypes lives in the per-dtype buffers."""

    treedef: Any
    dtypes: tuple[np.dtype, ...]  # one buffer per dtype, in first-seen leaf order
    slots: tuple[tuple[int, int, int, tuple[int, ...]], ...]  # per leaf: (buffer, offset, size, shape)
    sizes: tuple[int, ...]  # elements per buffer
    names: tuple[str, ...]  # per leaf: its key path, dotted ("1.critic.L_risk", "2.flags")

    @classmethod
    def of(cls, tree) -> "Layout":
        """The layout of ``tree`` (its leaves' shapes and dtypes; values are not read)."""
        with_paths, treedef = jax.tree_util.tree_flatten_with_path(tree)
        leaves = [leaf for _, leaf in with_paths]
        names = tuple(jax.tree_util.keystr(path, simple=True, separator=".") for path, _ in with_paths)
        dtypes: list[np.dtype] = []
        sizes: list[int] = []
        slots = []
        for leaf in leaves:
            dt = np.dtype(jnp.result_type(leaf))
            if dt not in dtypes:
                dtypes.append(dt)
                sizes.append(0)
            b = dtypes.index(dt)
            shape = tuple(int(n) for n in np.shape(leaf))
            size = int(np.prod(shape, dtype=int))
            slots.append((b, sizes[b], size, shape))
            sizes[b] += size
        return cls(treedef, tuple(dtypes), tuple(slots), tuple(sizes), names)

    def avals(self) -> list[jax.ShapeDtypeStruct]:
        return [jax.ShapeDtypeStruct((n,), dt) for n, dt in zip(self.sizes, self.dtypes)]

    def zeros(self) -> tuple[jax.Array, ...]:
        """Buffers of zeros (traceable): the template tree's leaves all zero after :meth:`unpack`."""
        return tuple(jnp.zeros(n, dt) for n, dt in zip(self.sizes, self.dtypes))

    def _check(self, tree) -> list:
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        if treedef != self.treedef:
            raise ValueError(f"packing: the tree's structure {treedef} is not the layout's {self.treedef}")
        return leaves

    def pack(self, tree) -> tuple[jax.Array, ...]:
        """The buffers of ``tree`` (traceable)."""
        leaves = self._check(tree)
        parts: list[list] = [[] for _ in self.dtypes]
        for leaf, name, (b, _, _, shape) in zip(leaves, self.names, self.slots):
            if tuple(np.shape(leaf)) != shape:
                raise ValueError(f"packing: {name} has shape {np.shape(leaf)}, the layout's {shape}")
            parts[b].append(jnp.ravel(jnp.asarray(leaf, self.dtypes[b])))
        return tuple(jnp.concatenate(p) if p else jnp.zeros((0,), dt) for p, dt in zip(parts, self.dtypes))

    def pack_host(self, tree) -> tuple[np.ndarray, ...]:
        """The buffers of ``tree`` as numpy arrays (no device call)."""
        leaves = self._check(tree)
        out = [np.empty(n, dt) for n, dt in zip(self.sizes, self.dtypes)]
        for leaf, (b, o, n, _) in zip(leaves, self.slots):
            out[b][o:o + n] = np.asarray(leaf, self.dtypes[b]).reshape(-1)
        return tuple(out)

    def unpack(self, bufs):
        """The tree from its buffers (traceable: static slices)."""
        self._check_bufs(bufs)
        leaves = [bufs[b][o:o + n].reshape(shape) for b, o, n, shape in self.slots]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def unpack_host(self, bufs):
        """The tree from host copies of its buffers (:meth:`host`): numpy views into them (read-only)."""
        host = self.host(bufs)
        return jax.tree_util.tree_unflatten(self.treedef, [host[b][o:o + n].reshape(shape) for b, o, n, shape in self.slots])

    def host(self, bufs) -> list[np.ndarray]:
        """Read-only host copies of the buffers (no copy of host buffers), for :meth:`leaf`."""
        host = [np.asarray(a) for a in bufs]
        self._check_bufs(host)
        for h in host:
            h.flags.writeable = False  # a device buffer's copy is read-only already; the views inherit it
        return host

    def leaf(self, host: list[np.ndarray], name: str) -> np.ndarray:
        """One leaf of host buffers by its dotted key path (a view; a hot path reads a few leaves
        without building the whole tree, ~35 us for the controller's carry)."""
        b, o, n, shape = self.slots[self._index[name]]
        return host[b][o:o + n].reshape(shape)

    def replace_host(self, host: list[np.ndarray], values: dict) -> tuple[list[np.ndarray], set[int]]:
        """Host buffers with the leaves named in ``values`` (dotted key path -> array, or a subtree
        under that path) replaced: ``(buffers, touched)``, where only the touched buffers are new
        copies (so a caller puts only those back on the device: setting one flag moves 11 booleans,
        not the whole carry)."""
        flat = {}
        for name, v in values.items():
            for path, leaf in jax.tree_util.tree_flatten_with_path(v)[0]:
                sub = jax.tree_util.keystr(path, simple=True, separator=".")
                flat[f"{name}.{sub}" if sub else name] = leaf
        slots = {n: self.slots[self._index[n]] for n in flat}
        touched = {b for b, _, _, _ in slots.values()}
        out = [h.copy() if b in touched else h for b, h in enumerate(host)]
        for n, (b, o, size, shape) in slots.items():
            v = np.asarray(flat[n], self.dtypes[b])
            if v.shape != shape:
                raise ValueError(f"packing: {n} has shape {shape}, the replacement {v.shape}")
            out[b][o:o + size] = v.reshape(-1)
        for b in touched:
            out[b].flags.writeable = False
        return out, touched

    @cached_property
    def _index(self) -> dict[str, int]:  # leaf name -> leaf number (cached_property writes __dict__: frozen is fine)
        return {nm: i for i, nm in enumerate(self.names)}

    def _check_bufs(self, bufs) -> None:
        if len(bufs) != len(self.dtypes) or any(tuple(np.shape(a)) != (n,) for a, n in zip(bufs, self.sizes)):
            raise ValueError(f"packing: expected buffers of sizes {self.sizes}, got {[np.shape(a) for a in bufs]}")

