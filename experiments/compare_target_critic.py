"""Stage 1 with a target critic (tau = 0.2) vs without (tau = 1): same start buffers, PRNG keys and
batches (1024 slots per update, 16 updates), validation TD loss every 4 updates.

    python experiments/compare_target_critic.py TRAIN_DIR [OUT.json]

TRAIN_DIR is a training output folder (covg train --out); its start buffers (TRAIN_DIR/buffers)
are reused when they match its config, else collected again. Prints one line per tau and writes
OUT.json (default target_critic_comparison.json).
"""
import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from covg_jax.control import controller as ctl
from covg_jax.learn import stages, train  # noqa: E402


def main() -> int:
    run_dir = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("out/train_paper_sim")
    out = Path(sys.argv[2]) if len(sys.argv) > 2 else Path("target_critic_comparison.json")
    cfg, tc0 = train.load_run_config(run_dir)
    tb, vb = train.cached_buffers(cfg, tc0, run_dir)
    val_slots = train.sample_slots(vb, jax.random.PRNGKey(tc0.val_seed + 7919), tc0.val_batch)
    res = {}
    for tau in (0.2, 1.0):
        tc = dataclasses.replace(tc0, critic=dataclasses.replace(tc0.critic, target_tau=tau, batch=1024), mode="critic")
        st = train.initial_state(cfg, tc, "critic", ctl.init_params(cfg, jnp.float32))
        upd, val = stages.get("critic").update_fn(cfg, tc), train._validate_fn(cfg, tc)
        rows = []
        for i in range(16):
            st, m = upd(st, tb)
            v = val(st["params"], val_slots) if (i + 1) % 4 == 0 else None
            L = np.asarray(st["params"].critic.L_risk)
            rows.append({"update": i + 1, "loss": float(m["loss"]), "cond_risk": float(m["cond_risk"]),
                         "max_eig_L_risk": float(np.linalg.eigvalsh(L).max()), "val_td": None if v is None else float(v["td_loss"])})
        res[tau] = rows
        print(tau, [(r["update"], round(r["loss"], 3), round(r["max_eig_L_risk"], 2), r["val_td"] and round(r["val_td"], 4)) for r in rows], flush=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
