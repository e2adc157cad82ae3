# Paper B (robust NMPC for constrained IBVS, seeds/001): Section IV simulation.
# Every value is marked "paper" (printed in paper B) or "ours" (left open by the paper; see
# docs/paper_b.md for each decision).
model:
  dt: 0.04                 # paper
  lam: 1.0                 # paper (focal length lambda)
  z_star: 0.5              # paper (desired pose [0, 0, 0.5, 0, 0, 0])
  target_edge: 0.2         # ours: paper says 0.1 m, but s* = +-0.2 at z* = 0.5, lambda = 1 implies 0.2 m
  s_star: [-0.2, -0.2, 0.2, -0.2, -0.2, 0.2, 0.2, 0.2]                 # paper
  s_init: [-0.008, 0.017, 0.258, 0.038, -0.009, 0.3413, 0.2774, 0.3332] # paper
  paper_initial_pose: [0.0894, 0.116, 0.6565, -1.3208, 0.0, -1.9008]   # paper (inconsistent; only reported)
  depth_range: [0.3, 1.2]  # ours: depths over which the "known z" C_f is estimated
limits:
  T_max: [0.2, 0.2, 0.2]   # paper (m/s)
  w_max: [0.2, 0.2, 0.2]   # paper (rad/s)
  u_box: [-0.5, 0.5]       # paper eq. B19
  v_box: [-0.38, 0.38]     # paper eq. B19
nmpc:
  horizon: 10              # paper N
  q: 5.0                   # paper Q = 5 I8
  r: 0.01                  # paper R = 0.01 I6
  p: 1.0                   # paper P = I8
  eps0: 0.1                # paper epsilon_0
  alpha_eps_f: 0.0         # paper
  terminal_circle: 0.025   # paper (radius per feature of the terminal set in the figures)
  tightening_cf: numerical # ours: C_f used in the Lemma 2 tightening (numerical|implied|printed|formula|none)
  tightening_xi: 0.01646   # ours: the controller is designed for the eq. B17 bound
  slack_weight: 1000.0     # ours: L1 weight of the softened state rows
  slack_quad: 1.0          # ours: quadratic weight of the slacks (keeps the QP Hessian SPD)
  scp_iters: 2             # ours: SCP (convexify + QP) iterations per sample, warm-started
  trust_region: 0.2        # ours: |V - V_lin| box of each SCP step (m/s, rad/s)
  qp_max_iter: 25          # ours: interior-point iterations of covg_jax.qp
  qp_polish: true          # ours: active-set polish of covg_jax.qp
bound:
  cf_printed: 1.11313708   # paper (Section IV A and B)
  xi_printed: 0.01646      # paper (eq. B17 value)
  cf_samples: 20000        # ours: dense sample of S_set x V_set for the numerical C_f
  cf_ascent_starts: 32     # ours: best samples refined by projected gradient ascent
  cf_ascent_steps: 200     # ours
  seed: 0                  # ours
experiment:
  steps: 150               # ours: 6 s at dt = 0.04
  stay_window: 50          # ours: "ends and stays" = every feature inside its circle over the last 2 s
  disturbance: twist       # ours: twist (rigid target, camera pushed) | features (eq. B11 point displacement)
  levels:                  # paper Figs. 3-6
    - {name: fig3_constant_z_0.01635, xi: 0.01635, z_model: constant}
    - {name: fig4_constant_z_0.017, xi: 0.017, z_model: constant}
    - {name: fig5_known_z_0.0162, xi: 0.0162, z_model: known}
    - {name: fig6_known_z_0.0169, xi: 0.0169, z_model: known}
  mc_ratios: [0.5, 1.0, 1.5, 2.0]  # ours: xi / xi_bound
  mc_z_model: constant     # ours
  mc_runs: 1000            # ours: >= 1000 disturbance sequences per level (about 11 min here; --runs N for fewer)
  mc_batch: 50             # ours: lax.map batch size over runs
  mc_start: desired        # ours: desired (test that E is kept) | initial (the printed features)
  mc_steps: 50             # ours: 2 s per Monte-Carlo run
  mc_window: 25            # ours: "ends and stays" = inside every circle over the last 1 s
  mc_dtype: float32        # ours: throughput (2 shared CPU cores)
  mc_scp_iters: 1          # ours: real-time-iteration SCP, warm-started from the shifted plan
  mc_qp_max_iter: 15       # ours
  ibvs_gain: 1.0           # ours: classical IBVS gain
  ibvs_steps: 250          # ours
  seed: 0                  # ours
