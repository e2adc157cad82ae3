# Offline pretraining on random scenes of the paper-simulation generator (docs/training.md).
# Stage 1 (critic TD, float32): 4096 slots per update, one closed-loop step each.
# Stage 2 (RBF risk map through the QP, float64): 16 slots x 4-step windows per update.
base: paper_sim
overrides: {}
train:
  mode: both
  seed: 0
  train_seed: 1001           # training scenes
  val_seed: 2002             # held-out validation scenes (disjoint seed)
  collect_scenes: 256        # start buffer: 256 scenes x 240 steps, a carry every 8 steps
  collect_steps: 240
  collect_stride: 8
  val_scenes: 32
  val_batch: 64
  val_window: 8
  val_every: 5
  critic:                    # stage 1 (learn/stage_critic.py)
    dtype: float32
    updates: 20
    batch: 4096
    window: 1
    inner_steps: 8
    lr: 0.05
    target_tau: 0.2
  rbf:                       # stage 2 (learn/stage_rbf.py)
    dtype: float64
    updates: 30
    batch: 16
    window: 4
    lr: 0.02                 # weights and bias
    shape_lr: 0.0005         # centres and log-widths: with 0.05 the map saturated (kappa = 1 everywhere) in 6 updates
  checkpoint_every: 5
  keep: 3
