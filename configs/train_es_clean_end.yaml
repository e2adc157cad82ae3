# The shipped ES run (issue 28; docs/training.md, "The lag end held"): 4096 distinct training scenes
# (16 generations x 256 fresh scenes, one antithetic pair each) on the D13 default. theta is the
# goal gain's logit on a clean plant (m_motion = 1) and the critic's two log-scales; the logit
# where m_motion (the plant's motion residual, D11) is 0 is held at the default's (neutral), so
# the goal gain falls linearly in the logit from the learned value on a clean plant to the
# default's on a plant that does not do what it is told. Two runs on the D13 default that learned
# that end too raised it with the clean one (1.8-1.9 under lag) and lost 2-3 points of stress.
# Trained on whole episodes of the sweep loop over fresh randomized scenes of four evaluation
# families (their generators and fault settings, the ES's own training seeds: the families'
# held-out seeds are never used here); stress and realistic sensors twice in the round robin.
#   covg train configs/train_es_clean_end.yaml --out out/train_es_clean_end   (resume: --resume)
description: ES on the goal gain on a clean plant (the lag end held), random, dense, realistic-sensor and stress scenes
families: [random, stress, realistic, dense, stress, realistic]
overrides:
  sim.steps: 500          # 25 s episodes (the default's successes end at 8-14 s)
  sim.chunk_size: 32      # chunks of 32 scenes stop as soon as their episodes end (256: the slowest of 256)
es:
  what: affine
  schedules: [goal_gain]
  features: [m_motion]    # theta: 2 logits (one held) + 2 critic scales
  generations: 16
  population: 2           # one antithetic pair per generation: the budget goes to scenes (4 parameters)
  scenes: 256             # fresh scenes per generation: 4096 distinct over the run
  sigma: 0.5
  lr: 0.3
  seed: 51000             # training scenes 51000 + 1000 g + family: disjoint from val_seed + i and the held-out 7001-7006
  val_seed: 31000
  val_scenes: 12
  val_every: 4
  w_final_error: 0.5      # the final error counts (a slower approach ends farther from converged)
  shaping: centered       # rewards minus the generation mean: a stress generation, where the gain moves success, outweighs a clean one
  affine_form: ends       # theta: the goal gain's logit on a clean plant (m_motion = 1); its end at m_motion = 0 is held (fixed_ends)
  fixed_ends: [m_motion]  # a lagging plant keeps the default's goal gain by construction (docs/training.md, "The lag end held")
