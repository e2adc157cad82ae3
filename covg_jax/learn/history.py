"""A training run's record: the per-update history (``STAGE/history.jsonl``, what a resume keeps up
to its checkpoint), the curves (``curves_STAGE.csv`` / ``.png``) and the run's settings
(``run.json``, what ``--resume`` checks)."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import jax
import numpy as np

from covg_jax.config import Config, config_to_dict
from covg_jax.learn.checkpoint import CheckpointError
from covg_jax.learn.settings import TrainConfig, nest_flat_keys, train_config_from_dict


def write_curves(out: Path, stage: str, rows: list[dict], loss_title: str = "") -> None:
    """``curves_STAGE.csv`` (every row) and ``curves_STAGE.png`` (the training loss, the held-out
    validation figures); a figure that cannot be drawn is a warning, never a failed run."""
    if not rows:
        return
    keys = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    path = out / f"curves_{stage}.csv"
    tmp = path.with_suffix(".csv.tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in keys})
    tmp.replace(path)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        tr = [r for r in rows if r.get("loss", "") != ""]
        axes[0].plot([r["update"] for r in tr], [r["loss"] for r in tr], label="train loss (batch before its update)")
        axes[0].set_yscale("log")
        axes[0].set_xlabel("update")
        axes[0].set_title(f"{stage}: training loss ({loss_title})" if loss_title else f"{stage}: training loss")
        vr = [r for r in rows if r.get("val_objective", "") != ""]
        if vr:
            ax = axes[1]
            ax.plot([r["update"] for r in vr], [r["val_objective"] for r in vr], "o-", label="val objective J")
            ax.plot([r["update"] for r in vr], [r["val_td_loss"] for r in vr], "s-", label="val TD loss")
            ax.set_yscale("log")
            ax.set_xlabel("update")
            ax.set_title("held-out validation windows")
            ax.legend()
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(out / f"curves_{stage}.png", dpi=110)
        plt.close(fig)
    except Exception as exc:  # noqa: BLE001 - a figure must never break a training run
        print(f"warning: could not draw curves_{stage}.png: {exc}")


def history_path(out: Path, stage: str) -> Path:
    return out / stage / "history.jsonl"


def load_history(out: Path, stage: str, upto: int) -> list[dict]:
    p = history_path(out, stage)
    if not p.exists():
        return []
    rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["update"] <= upto]


def save_history(out: Path, stage: str, rows: list[dict]) -> None:
    p = history_path(out, stage)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in rows))
    tmp.replace(p)


def host_floats(d: dict) -> dict:
    """A dict of device scalars as Python floats and bools (a history row)."""
    return {k: (float(v) if np.ndim(v) == 0 and not isinstance(v, (bool, np.bool_)) and np.asarray(v).dtype != bool else bool(v))
            for k, v in jax.device_get(d).items()}


def save_run_config(out: Path, cfg: Config, tc: TrainConfig, raw: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    doc = {"config": config_to_dict(cfg), "train": dataclasses.asdict(tc), "source": raw}
    p = out / "run.json"
    tmp = out / "run.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(p)


def check_run_config(out: Path, cfg: Config, tc: TrainConfig) -> None:
    p = out / "run.json"
    if not p.exists():
        raise CheckpointError(f"--resume: {p} is missing: {out} is not a training output folder")
    doc = json.loads(p.read_text())
    if doc["config"] != json.loads(json.dumps(config_to_dict(cfg))) or doc["train"] != json.loads(json.dumps(dataclasses.asdict(tc))):
        raise CheckpointError(f"--resume: the config differs from the one {out} was trained with ({p})")


def load_run_config(out: str | Path) -> tuple[Config, TrainConfig]:
    from covg_jax.config import config_from_dict

    p = Path(out) / "run.json"
    if not p.exists():
        raise CheckpointError(f"{p} is missing: {out} is not a training output folder")
    doc = json.loads(p.read_text())
    return config_from_dict(doc["config"]), train_config_from_dict(nest_flat_keys(doc["train"]))  # older runs: flat stage keys
