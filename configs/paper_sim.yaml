# Paper A, section IV.A: the comparative simulation (Fig. 3).
# Values printed in the paper are marked "paper"; every other value is ours (the paper leaves it
# open), chosen once and kept fixed so that results are comparable across versions.

camera:                     # ours: a 640x480 pinhole, ~77 deg horizontal field of view
  fx: 400.0
  fy: 400.0
  cx: 320.0
  cy: 240.0
  width: 640
  height: 480
  border_px: 20.0           # FOV box of eq. 40: [border, size - border]
  interaction: current      # current | desired | mean

robot:                      # ours: a small differential-drive base with a pan-tilt head
  radius: 0.30              # r_rob
  safety_buffer: 0.15       # rho_s; r_f = 0.45 m
  pan_offset: [0.10, 0.0, 0.45]     # pan axis origin in the base frame
  tilt_offset: [0.0, 0.0, 0.05]     # tilt axis origin in the pan frame
  camera_offset: [0.04, 0.0, 0.02]  # optical centre in the tilt frame
  v_min: 0.0               # the lidar looks forward only: no reversing
  v_max: 0.8
  omega_max: 1.0
  pan_rate_max: 1.5
  tilt_rate_max: 1.5
  pan_min: -2.6
  pan_max: 2.6
  tilt_min: -1.2            # negative tilt looks up (docs/conventions.md)
  tilt_max: 0.8
  accel_max: [1.5, 3.0, 6.0, 6.0]   # |du|/dt limits for [v, omega, psi_dot, phi_dot]

lidar:                      # ours: a 2D forward lidar in the base plane
  fov_deg: 180.0
  num_beams: 181
  max_range: 8.0
  range_noise_std: 0.0
  offset_x: 0.0
  corridor_half_width: 0.45 # rho_v (eq. 10), equal to r_f

scene:
  # paper, eq. 48: four target points in the world frame (rows x, y, z; one column per point)
  target_points:
    - [6.0, 6.0, 4.0, 4.0]
    - [6.0, 4.0, 6.0, 4.0]
    - [2.0, 2.0, 1.0, 1.0]
  # ours: the desired features s* are the projection of the target from this state, with the
  # gimbal pointing at the target centroid. The paper says "in the vicinity of (5, 5)": the tilted
  # panel of eq. 48 is seen well only from its +x side, so the goal is 3 m east of its centre.
  desired_state: [8.0, 5.0, 3.14159265, 0.0, 0.0]
  # ours: start south-east of the goal, heading for it, gimbal pointing at the target
  start_state: [12.0, 1.0, 2.42, 0.0, 0.0]
  point_gimbal_at_target: true
  max_obstacles: 8
  max_vertices: 8
  # ours: non-convex obstacles between start and goal, built from convex pieces. The direct
  # route is blocked by an L-shaped wall (a bar across the route, a leg at its south-west end);
  # the free way round is north of the bar; a U-shaped pocket south of the route is a trap.
  obstacles:
    - {kind: box, center: [10.0, 3.0], size: [2.4, 0.3], yaw: 0.85}    # L: bar across the route
    - {kind: box, center: [9.55, 1.7], size: [0.3, 1.2], yaw: 0.85}    # L: leg at its south-west end
    - {kind: box, center: [7.9, 2.0], size: [0.25, 1.4], yaw: 0.0}     # U: back
    - {kind: box, center: [8.4, 1.3], size: [1.0, 0.25], yaw: 0.0}     # U: lower arm
    - {kind: box, center: [8.4, 2.7], size: [1.0, 0.25], yaw: 0.0}     # U: upper arm
    - {kind: circle, center: [10.6, 5.4], radius: 0.35}                # post north of the route
    - {kind: circle, center: [11.0, 0.2], radius: 0.3}                 # post near the start
  motion:                   # static target
    velocity: [0.0, 0.0, 0.0]
  random:                   # sweeps: obstacles between start and goal, jittered poses
    num_obstacles_min: 2
    num_obstacles_max: 5
    box_fraction: 0.5
    radius_min: 0.2
    radius_max: 0.5
    box_side_min: 0.3
    box_side_max: 1.4
    lateral_spread: 1.5
    along_min: 0.2
    along_max: 0.7
    start_clearance: 0.4
    start_xy_jitter: 0.8
    start_heading_jitter: 0.4
    target_xy_jitter: 1.0
    target_yaw_jitter: 0.3
    pointing_jitter: 0.05
    candidates: 8

controller:
  name: covg_mpc
  horizon: 10                                   # paper: H = 10
  q_track: [1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2, 1.2]  # paper: Q_track = 1.2 I_8
  q_theta: 0.8                                  # paper: Q_theta = 0.8
  r: [0.1, 0.1, 0.05, 0.05]                     # paper: R = diag(0.1, 0.1, 0.05, 0.05)
  s: [0.05, 0.05, 0.05, 0.05]                   # ours (the hardware value)
  gain_k: 1.0
  alpha: 2.0
  mu: 0.0
  lambda_g: 0.001
  lambda_b: 0.001
  pixel_scale: 400.0
  border_band_px: 60.0
  border_gain: 2.0
  unreliable_weight: 0.05
  corridor_speed_limit: true
  vicg:
    s_v: 1.5
    k_a: 0.5
    k_vicg: 5.0               # ours (the paper prints 1.2 for its hardware run only): 1.2 and 3.0 stall at the L-wall here
    k_p: 1.0
    eps: 0.05
    sector_deg: 70.0
    sector_ramp_deg: 15.0
    kappa_m: 1.0
    kappa_f: 4.0
    exp_cap: 2.0
    obstacle_point_radius: 0.05
    center_ramp_deg: 2.0
    gate_nominal: true
  adp:
    gamma: 0.98
    alpha_td: 0.01
    num_centres: 16
    p_init: 1.0
    obstacle_scale: 1.0
    enabled: true
  qp:
    backend: active_set
    max_iter: 30
    tol: 1.0e-11
    fov_slack_weight: 10.0
    fov_slack_linear: 500.0
  depth:
    z_init: 4.0
    z_min: 0.2
    z_max: 20.0
    gain: 0.5
    min_excitation: 0.001

sim:
  dt: 0.05
  steps: 600                # 30 s
  pixel_noise_std: 0.0
  seed: 0
  success_px: 10.0
  success_hold: 1.0
  stall_time: 5.0
  stall_speed: 0.02
  lost_time: 1.0
  goal_radius: 1.0
  end_on_success: true
  chunk_size: 256
  batching: map             # lax.map(batch_size=map_batch) inside a chunk: ~2x vmap for the QP here (bench_qp)
  map_batch: 8
  segment_s: 2.0            # a chunk runs in 2 s segments: progress within the chunk, stop once all its episodes ended
