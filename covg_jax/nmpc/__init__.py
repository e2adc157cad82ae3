"""Paper B: robust NMPC for constrained IBVS of a free-flying camera (seeds/001), its ISS
disturbance bound (eq. B13-B17) and the reproduction of its Section IV.

Modules: `model` (eq. B1-B11, 3D simulator), `iss` (Lemmas 1-4, eq. B17, numerical C_f),
`nmpc` (eq. B12a-d by sequential convex programming over covg_jax.qp), `ibvs` (classical IBVS),
`config` (YAML), `experiment` (runs, Monte Carlo, figures), `cli` (`covg iss-bound`,
`covg reproduce paper-b`).
"""
