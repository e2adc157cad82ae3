"""Training checkpoints with orbax-checkpoint: atomic, the last K kept, verified on restore.

    ckpt = Checkpointer(directory, keep=3)
    ckpt.save(step, state)                       # any pytree of arrays (params, optimizer state, PRNG key, ...)
                                                 # (across processes: called by every process, written once)
    step, state = ckpt.restore_latest(template)  # newest *good* checkpoint, shapes/dtypes of ``template``

Layout: ``directory/<step>/`` is one orbax checkpoint with two items,

* ``state``: the pytree's leaves as a flat dict ``{"l00000": array, ...}`` (orbax ``StandardSave``);
* ``meta``: JSON with the step, the leaves' key paths, shapes and dtypes, and a SHA-256 content hash
  of their bytes (``content_sha256``).

Atomic writes: orbax writes each step into a temporary ``<step>.orbax-checkpoint-tmp-*`` folder and
renames it into place once complete, so a crash mid-write leaves a *partial* temporary folder,
never a half-written ``<step>/``. Older steps beyond ``keep`` are deleted after a save.

Restore checks every candidate, newest first: it must load (a step folder with a missing item or
an unreadable file is *partial*), its leaf names, shapes and dtypes must match ``template`` and its
content hash must match the stored one (else *corrupted*). A bad checkpoint is reported (a
``CheckpointWarning`` naming the step and why) and the next older one is tried; when none is good,
or there is none, a :class:`CheckpointError` says so and lists what was found.
"""

from __future__ import annotations

import hashlib
import json
import re
import warnings
from pathlib import Path

import jax
import numpy as np

FORMAT = "covg-train-checkpoint/1"


class CheckpointError(RuntimeError):
    """No usable checkpoint: missing, partial or corrupted (the message says which and where)."""


class CheckpointWarning(UserWarning):
    """A checkpoint was skipped (partial or corrupted); an older one is used."""


def leaves_with_names(tree) -> tuple[list[str], list[np.ndarray]]:
    """Key-path names and host numpy copies of a pytree's leaves (in ``tree_flatten`` order)."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    names = [jax.tree_util.keystr(p) for p, _ in flat]
    arrays = [np.asarray(jax.device_get(v)) for _, v in flat]
    return names, arrays


def content_hash(names: list[str], arrays: list[np.ndarray]) -> str:
    """SHA-256 over (name, dtype, shape, C-order bytes) of every leaf."""
    h = hashlib.sha256()
    for n, a in zip(names, arrays):
        a = np.ascontiguousarray(a)
        h.update(n.encode())
        h.update(str(a.dtype).encode())
        h.update(repr(tuple(a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _save_from_file(path: str) -> None:
    """The child of :meth:`Checkpointer.save` with ``solo``: a single-process save of the leaves
    in the ``.npz`` at ``path``."""
    with np.load(path) as z:
        job = json.loads(str(z["_job"]))
        arrays = [z[f"l{i:05d}"] for i in range(len(job["names"]))]
    ck = Checkpointer(job["directory"], keep=job["keep"])
    try:
        ck.save_arrays(job["step"], job["names"], arrays, job["extra"])
    finally:
        ck.close()


def _ocp():
    import orbax.checkpoint as ocp

    return ocp


class Checkpointer:
    """Save / restore training states under ``directory`` (see the module docstring)."""

    def __init__(self, directory: str | Path, keep: int = 3, solo: bool = False):
        if keep < 1:
            raise ValueError(f"keep: must be >= 1 (got {keep!r})")
        self.directory = Path(directory).absolute()
        self.keep = int(keep)
        self.solo = bool(solo)
        self._mgr = None

    # orbax manager, created lazily (it creates the directory). Across processes every process
    # calls save: orbax syncs them and process 0 writes (see save for ``solo``)
    def _manager(self):
        if self._mgr is None:
            ocp = _ocp()
            opts = ocp.CheckpointManagerOptions(max_to_keep=self.keep, create=True, enable_async_checkpointing=False)
            self._mgr = ocp.CheckpointManager(self.directory, item_names=("state", "meta"), options=opts)
        return self._mgr

    def close(self) -> None:
        if self._mgr is not None:
            self._mgr.close()
            self._mgr = None

    def __enter__(self) -> "Checkpointer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def save(self, step: int, state, extra: dict | None = None) -> Path:
        """Write ``state`` as checkpoint ``step`` (blocking, atomic); prune to the last ``keep``.

        ``solo`` (a survivor of a multi-process run, the others gone): orbax writes host arrays
        from process 0 only and syncs every process, so the state goes through a file to a
        single-process child that saves it (:func:`_save_from_file`)."""
        names, arrays = leaves_with_names(state)
        if self.solo and jax.process_count() > 1:
            return self._save_in_child(step, names, arrays, extra)
        return self.save_arrays(step, names, arrays, extra)

    def save_arrays(self, step: int, names: list[str], arrays: list[np.ndarray], extra: dict | None = None) -> Path:
        """:meth:`save` of leaves already flattened to ``(names, host arrays)``."""
        ocp = _ocp()
        meta = {
            "format": FORMAT,
            "step": int(step),
            "names": names,
            "shapes": [list(a.shape) for a in arrays],
            "dtypes": [str(a.dtype) for a in arrays],
            "content_sha256": content_hash(names, arrays),
            "extra": extra or {},
        }
        items = {f"l{i:05d}": a for i, a in enumerate(arrays)}
        mgr = self._manager()
        mgr.save(int(step), args=ocp.args.Composite(state=ocp.args.StandardSave(items), meta=ocp.args.JsonSave(meta)), force=True)
        mgr.wait_until_finished()
        return self.directory / str(int(step))

    def _save_in_child(self, step: int, names, arrays, extra) -> Path:
        import os
        import subprocess
        import sys
        import tempfile

        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".solo-save-", suffix=".npz", dir=self.directory.parent)
        os.close(fd)
        try:
            np.savez(tmp, **{f"l{i:05d}": a for i, a in enumerate(arrays)},
                     _job=np.asarray(json.dumps({"directory": str(self.directory), "keep": self.keep, "step": int(step),
                                                 "names": names, "extra": extra or {}})))
            env = dict(os.environ, JAX_PLATFORMS="cpu")  # the parent keeps its accelerator
            code = "import sys; from covg_jax.learn.checkpoint import _save_from_file; _save_from_file(sys.argv[1])"
            r = subprocess.run([sys.executable, "-c", code, tmp], env=env, capture_output=True, text=True, timeout=600)
            if r.returncode != 0:
                last = (r.stderr.strip().splitlines() or ["no output"])[-1][:200]
                raise CheckpointError(f"checkpoint step {step} in {self.directory}: the saving child failed ({last})")
        finally:
            Path(tmp).unlink(missing_ok=True)
        return self.directory / str(int(step))

    # ---------------------------------------------------------------------------------------
    def scan(self) -> tuple[list[int], list[str]]:
        """Finished step folders (newest first) and the names of partial (temporary) folders."""
        if not self.directory.exists():
            return [], []
        steps, partial = [], []
        for p in self.directory.iterdir():
            if p.is_dir() and re.fullmatch(r"\d+", p.name):
                steps.append(int(p.name))
            elif ".orbax-checkpoint-tmp" in p.name:
                partial.append(p.name)
        return sorted(steps, reverse=True), sorted(partial)

    def _read_meta(self, step: int) -> dict:
        where = self.directory / str(step)
        files = [f for f in (where / "meta").rglob("*") if f.is_file() and f.name != "commit_success.txt"]
        try:
            meta = json.loads(files[0].read_text())
        except Exception as exc:  # noqa: BLE001 - any failure means the meta is unusable
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is corrupted: meta unreadable ({type(exc).__name__}: {exc})") from exc
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is corrupted: meta format {meta.get('format') if isinstance(meta, dict) else None!r}, expected {FORMAT!r}")
        return meta

    def restore_arrays(self, step: int) -> tuple[list[str], list[np.ndarray], dict]:
        """``(names, arrays, meta)`` of checkpoint ``step``, shapes from its meta, hash-verified."""
        ocp = _ocp()
        where = self.directory / str(step)
        missing = [n for n in ("state", "meta") if not (where / n).exists()]
        if missing:
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is partial: missing item(s) {missing}")
        meta = self._read_meta(step)
        try:
            abstract = {f"l{i:05d}": np.zeros(sh, np.dtype(dt)) for i, (sh, dt) in enumerate(zip(meta["shapes"], meta["dtypes"]))}
        except (KeyError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is corrupted: meta shapes/dtypes unusable ({exc})") from exc
        mgr = ocp.CheckpointManager(self.directory, item_names=("state", "meta"),
                                    options=ocp.CheckpointManagerOptions(create=False, enable_async_checkpointing=False))
        try:
            restored = mgr.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract), meta=ocp.args.JsonRestore()))
            items = restored["state"]
        except Exception as exc:  # noqa: BLE001 - orbax raises many kinds; all mean "cannot be read"
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is partial or unreadable: {type(exc).__name__}: {str(exc)[:300]}") from exc
        finally:
            mgr.close()
        names = list(meta["names"])
        arrays = []
        for i, n in enumerate(names):
            a = np.asarray(items[f"l{i:05d}"])
            if list(a.shape) != list(meta["shapes"][i]) or str(a.dtype) != meta["dtypes"][i]:
                raise CheckpointError(f"checkpoint step {step} in {self.directory} is corrupted: leaf {n} reads as {a.shape} {a.dtype}, its meta says {tuple(meta['shapes'][i])} {meta['dtypes'][i]}")
            arrays.append(a)
        h = content_hash(names, arrays)
        if h != meta.get("content_sha256"):
            raise CheckpointError(f"checkpoint step {step} in {self.directory} is corrupted: content hash {h[:12]}... != stored {str(meta.get('content_sha256'))[:12]}...")
        return names, arrays, meta

    def restore(self, step: int, template, exact_shapes: bool = True):
        """Checkpoint ``step`` as a pytree shaped like ``template`` (with ``exact_shapes=False`` only
        its structure and dtypes: leaf shapes come from the stored meta); raises :class:`CheckpointError`
        saying whether it is partial (does not load), corrupted (hash, meta) or of another run."""
        names, arrays, meta = self.restore_arrays(step)
        t_names, t_arrays = leaves_with_names(template)
        if names != t_names:
            diff = sorted(set(names) ^ set(t_names))[:3]
            raise CheckpointError(f"checkpoint step {step} in {self.directory} does not match this run: {len(names)} leaves, expected {len(t_names)}; e.g. {diff} (different training settings?)")
        for n, a, t in zip(names, arrays, t_arrays):
            if a.dtype != t.dtype or (exact_shapes and a.shape != t.shape):
                raise CheckpointError(f"checkpoint step {step} in {self.directory} does not match this run: leaf {n} has shape {a.shape} {a.dtype}, expected {t.shape} {t.dtype}")
        treedef = jax.tree_util.tree_structure(template)
        return jax.tree_util.tree_unflatten(treedef, arrays), meta

    def restore_latest(self, template=None, exact_shapes: bool = True):
        """``(step, state, meta)`` of the newest good checkpoint; bad ones are warned about and skipped.
        With ``template=None`` the state is a ``{key path: array}`` dict.

        Raises :class:`CheckpointError` if there is no checkpoint or none is good."""
        steps, partial = self.scan()
        for p in partial:
            warnings.warn(CheckpointWarning(f"{self.directory / p}: partial (interrupted) checkpoint write, ignored"), stacklevel=2)
        if not steps:
            extra = f" (only partial writes: {partial})" if partial else ""
            raise CheckpointError(f"no checkpoint found in {self.directory}{extra}")
        problems = []
        for s in steps:
            try:
                if template is None:
                    names, arrays, meta = self.restore_arrays(s)
                    state = dict(zip(names, arrays))
                else:
                    state, meta = self.restore(s, template, exact_shapes)
            except CheckpointError as exc:
                problems.append(str(exc))
                warnings.warn(CheckpointWarning(f"{exc}; trying an older checkpoint"), stacklevel=2)
                continue
            return s, state, meta
        raise CheckpointError(f"no good checkpoint in {self.directory}: " + "; ".join(problems))
