# Evolution strategy on the context map's affine part (D11, docs/training.md): the goal gain's
# bias and its affine weights on the 8 context features (and the critic's two scales; the other
# schedules neutral), trained on whole episodes of the sweep loop over fresh randomized scenes of
# four evaluation families (their generators and fault settings, the ES's own training seeds: the
# families' held-out seeds are never used here). The map sees m_motion, the plant's motion
# residual, so it can slow the final approach where the plant lags. Stress and realistic sensors
# come twice in the round robin: the goal gain's trade-off lives there.
#   covg train configs/train_es_affine.yaml --out out/train_es_affine     (resume: --resume)
description: ES on the goal gain's affine map over random, dense, realistic-sensor and stress scenes
families: [random, stress, realistic, dense, stress, realistic]
overrides:
  sim.steps: 500          # 25 s episodes (the default's successes end at 8-14 s)
es:
  what: affine
  schedules: [goal_gain]  # 1 bias + 2 critic scales + 8 affine weights
  affine_form: slope      # theta holds the slopes A
  generations: 12
  population: 8
  scenes: 24              # fresh scenes per generation: 288 distinct over the run
  sigma: 0.5
  lr: 0.25
  seed: 41000             # training scenes 41000 + 1000 g + family: disjoint from val_seed + i and the held-out 7001-7006
  val_seed: 31000
  val_scenes: 12
  val_every: 4
  w_final_error: 0.5      # the final error counts (a slower approach ends farther from converged)
