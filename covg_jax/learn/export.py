"""Export of a trained checkpoint to a deployable bundle (``covg export``, docs/export.md)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from covg_jax.bundle import write_bundle


def export_checkpoint(checkpoint: str | Path, out: str | Path, dtype: str = "float64", with_function: bool = True) -> Path:
    """Bundle the trained parameters of a training output folder (``covg export``)."""
    from covg_jax.learn import train

    cfg, tc, params, info = train.final_params(checkpoint)
    return write_bundle(out, cfg, params, dtype=dtype, with_function=with_function,
                        source={"checkpoint": str(Path(checkpoint).resolve()), **info, "train": dataclasses.asdict(tc)})
