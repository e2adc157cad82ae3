# The gradient signal beside the ES (issue 28 item 2; docs/training.md "Two signals"): the same
# parameter as the shipped ES run (configs/train_es_clean_end.yaml), the goal gain's logit on a
# clean plant with its end at m_motion = 0 held neutral (the bias frozen, A[m_motion, goal_gain]
# learned), by gradients of the closed-loop objective J through 8-step windows of the sweeps'
# episode loop (the QP's VJP), float64. Domain randomization: the start buffer is rolled out from
# 4096 distinct random scenes under the realistic family's sensor and actuator faults (1 px pixel
# noise, 1 cm range noise, one step of latency, +-10% actuator gain, +-3% intrinsics, rare dropouts
# and spurious returns), each episode's draws its own.
#   covg train configs/train_grad_context.yaml --out out/train_grad_context   (resume: --resume)
base: paper_sim
overrides:
  sim.pixel_noise_std: 1.0
  lidar.range_noise_std: 0.01
  faults.actuator_delay_steps: 1.0
  faults.actuator_gain_error: 0.1
  faults.intrinsics_error: 0.03
  faults.feature_dropout_prob: 0.01
  faults.lidar_dropout_prob: 0.01
  faults.lidar_spurious_prob: 0.001
train:
  mode: context
  seed: 0
  train_seed: 61000          # training scenes: disjoint from the evaluation families' seeds (7001+, 8001+)
  val_seed: 62000
  collect_scenes: 4096       # 4096 distinct training scenes, a carry every 24 steps of their first 12 s
  collect_steps: 240
  collect_stride: 24
  val_scenes: 32
  val_batch: 64
  val_window: 8
  val_every: 5
  context:
    dtype: float64
    updates: 60
    batch: 64
    window: 8
    lr: 0.05
    schedules: [goal_gain]
    features: [m_motion]
    learn_bias: false        # the logit at m_motion = 0 stays the default's, as the ES's fixed_ends
  checkpoint_every: 5
  keep: 3
