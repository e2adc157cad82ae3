"""Atomic replacement of an output folder (sweeps, robustness outputs, bundles)."""

from __future__ import annotations

import contextlib
import os
import shutil
from pathlib import Path


def swap_into_place(tmp: Path, dest: Path) -> None:
    """Move the complete folder ``tmp`` to ``dest`` in one rename, replacing an existing ``dest``
    (moved aside first and deleted after), so readers see the old complete set or the new one."""
    if dest.exists():
        old = dest.parent / f".{dest.name}.old-{os.getpid()}"
        dest.rename(old)
        tmp.rename(dest)
        shutil.rmtree(old)
    else:
        tmp.rename(dest)


@contextlib.contextmanager
def atomic_folder(dest: Path, tag: str = "partial"):
    """Yield a fresh hidden folder beside ``dest`` to write into; on success it replaces ``dest``
    (:func:`swap_into_place`), on any exception it is deleted and ``dest`` is left as it was."""
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.parent / f".{dest.name}.{tag}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        swap_into_place(tmp, dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
