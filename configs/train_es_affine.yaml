# Evolution strategy on the context map's affine part (D11, docs/training.md): the bias, the
# critic's two scales and A (8 features x 5 schedules), RBF weights 0, trained on whole episodes of
# the sweep loop over fresh randomized scenes of four evaluation families (their generators and
# fault settings, the ES's own training seeds: the families' held-out seeds are never used here).
# The map sees m_motion, the plant's motion residual, so it can schedule the guidance on faults.
#   covg train configs/train_es_affine.yaml --out out/train_es_affine     (resume: --resume)
description: ES on the context map's affine part over random, dense, realistic-sensor and stress scenes
families: [random, dense, realistic, stress]
overrides:
  sim.steps: 500          # 25 s episodes (the default's successes end at 8-14 s)
es:
  what: affine            # 5 + 2 + 40 parameters
  generations: 12
  population: 16
  scenes: 16              # fresh scenes per generation: 192 distinct over the run
  sigma: 0.5
  lr: 0.15
  seed: 21000
  val_seed: 31000
  val_scenes: 12
  val_every: 4
