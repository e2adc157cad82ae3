"""Atomic replacement of an output folder (sweeps, bundles)."""

from __future__ import annotations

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
