# 4096 distinct training scenes in one run (16 generations x 256 fresh scenes, one antithetic pair
# each). Evolution strategy on the goal gain's dependence on the plant (D11, docs/training.md): theta is
# the goal gain's logit on a clean plant (the reference context c = 1), its logit where m_motion
# (the plant's motion residual) is 0, and the critic's two scales; every other schedule and
# feature neutral.
# Trained on whole episodes of the sweep loop over fresh randomized scenes of four evaluation
# families (their generators and fault settings, the ES's own training seeds: the families'
# held-out seeds are never used here); stress and realistic sensors twice in the round robin.
#   covg train configs/train_es_motion_4096.yaml --out out/train_es_motion_4096   (resume: --resume)
description: ES on the goal gain over the motion residual, random, dense, realistic-sensor and stress scenes
families: [random, stress, realistic, dense, stress, realistic]
overrides:
  sim.steps: 500          # 25 s episodes (the default's successes end at 8-14 s)
  sim.chunk_size: 32      # chunks of 32 scenes stop as soon as their episodes end (256: the slowest of 256)
es:
  what: affine
  schedules: [goal_gain]
  features: [m_motion]    # 1 logit + 1 slope + 2 critic scales
  generations: 16
  population: 2           # one antithetic pair per generation: the budget goes to scenes (4 parameters)
  scenes: 256             # fresh scenes per generation: 4096 distinct over the run
  sigma: 0.5
  lr: 0.3
  seed: 47000             # training scenes 47000 + 1000 g + family: disjoint from val_seed + i and the held-out 7001-7006
  val_seed: 31000
  val_scenes: 12
  val_every: 4
  w_final_error: 0.5      # the final error counts (a slower approach ends farther from converged)
  shaping: centered       # rewards minus the generation mean: a stress generation, where the gain moves success, outweighs a clean one
  affine_form: ends       # theta: the goal gain's logit on a clean plant (m_motion = 1) and at m_motion = 0
