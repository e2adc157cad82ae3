# Evolution strategy on the goal gain's dependence on the plant (D11, docs/training.md): theta is
# the goal gain's logit on a clean plant (the reference context c = 1), its logit where m_motion
# (the plant's motion residual) is 0, and the critic's two scales; every other schedule and
# feature neutral.
# Trained on whole episodes of the sweep loop over fresh randomized scenes of four evaluation
# families (their generators and fault settings, the ES's own training seeds: the families'
# held-out seeds are never used here); stress and realistic sensors twice in the round robin.
#   covg train configs/train_es_motion.yaml --out out/train_es_motion     (resume: --resume)
description: ES on the goal gain over the motion residual, random, dense, realistic-sensor and stress scenes
families: [random, stress, realistic, dense, stress, realistic]
overrides:
  sim.steps: 500          # 25 s episodes (the default's successes end at 8-14 s)
es:
  what: affine
  schedules: [goal_gain]
  features: [m_motion]    # 1 logit + 1 slope + 2 critic scales
  generations: 12
  population: 8
  scenes: 24              # fresh scenes per generation: 288 distinct over the run
  sigma: 0.5
  lr: 0.3
  seed: 41000             # training scenes 41000 + 1000 g + family: disjoint from val_seed + i and the held-out 7001-7006
  val_seed: 31000
  val_scenes: 12
  val_every: 4
  w_final_error: 0.5      # the final error counts (a slower approach ends farther from converged)
  shaping: centered       # rewards minus the generation mean: a stress generation, where the gain moves success, outweighs a clean one
  affine_form: ends       # theta: the goal gain's logit on a clean plant (m_motion = 1) and at m_motion = 0
