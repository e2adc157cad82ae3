# A tiny training run for tests and smoke checks (seconds per update, not meaningful results).
base: paper_sim
overrides:
  lidar.num_beams: 31
  controller.horizon: 4
  sim.map_batch: 4
train:
  mode: both
  seed: 0
  train_seed: 11
  val_seed: 12
  collect_scenes: 4
  collect_steps: 8
  collect_stride: 4
  val_scenes: 4
  val_batch: 4
  val_window: 2
  val_every: 2
  critic:
    updates: 4
    batch: 8
    window: 1
    inner_steps: 2
  rbf:
    updates: 4
    batch: 2
    window: 2
  checkpoint_every: 2
  keep: 2
