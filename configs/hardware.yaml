# Paper A, section IV.B: the hardware-style experiment (Figs. 4-6), 50 Hz loop.
# Values printed in the paper are marked "paper"; the rest are ours and kept fixed.

camera:                     # ours: a ZED 2i-like left camera at 640x360
  fx: 350.0
  fy: 350.0
  cx: 320.0
  cy: 180.0
  width: 640
  height: 360
  border_px: 20.0
  interaction: current

robot:                      # ours: a four-wheeled differential-drive base with a 2-axis gimbal
  radius: 0.30
  safety_buffer: 0.30       # paper: 0.3 m safety threshold on the obstacle distance
  pan_offset: [0.10, 0.0, 0.50]
  tilt_offset: [0.0, 0.0, 0.06]
  camera_offset: [0.05, 0.0, 0.02]
  v_min: 0.0               # the lidar looks forward only: no reversing
  v_max: 0.6
  omega_max: 1.0
  pan_rate_max: 1.5
  tilt_rate_max: 1.5
  pan_min: -2.6
  pan_max: 2.6
  tilt_min: -1.0
  tilt_max: 0.8
  accel_max: [1.0, 2.5, 6.0, 6.0]

lidar:
  fov_deg: 180.0
  num_beams: 181
  max_range: 8.0
  range_noise_std: 0.01     # ours: 1 cm range noise
  offset_x: 0.1
  corridor_half_width: 0.6

scene:
  # ours: a 0.2 m ArUco-like square marker held 1.0 m high, facing -x (its normal points to -x),
  # carried by a person along a cluttered passage; the robot starts at the viewing pose, so the
  # task is to keep the marker at s* while following it around the clutter (paper A Figs. 4-6).
  target_points:
    - [1.8, 1.8, 1.8, 1.8]
    - [0.1, -0.1, -0.1, 0.1]
    - [1.1, 1.1, 0.9, 0.9]
  desired_state: [0.0, 0.0, 0.0, 0.0, 0.0]   # ours: s* seen from 1.8 m behind the marker
  start_state: [0.0, 0.0, 0.0, 0.0, 0.0]
  point_gimbal_at_target: true
  max_obstacles: 8
  max_vertices: 8
  # ours: a passage between two walls 4 m apart, with posts and a crate near the marker's path
  obstacles:
    - {kind: box, center: [4.0, 2.0], size: [10.0, 0.2], yaw: 0.0}
    - {kind: box, center: [4.0, -2.0], size: [10.0, 0.2], yaw: 0.0}
    - {kind: circle, center: [2.6, 0.25], radius: 0.15}
    - {kind: box, center: [4.0, -0.85], size: [0.4, 0.4], yaw: 0.4}
    - {kind: circle, center: [5.4, 0.3], radius: 0.15}
  motion:                   # ours: the marker is carried 4.5 m along the passage, weaving, in 20 s
    velocity: [0.0, 0.0, 0.0]
    waypoint_times: [0.0, 5.0, 10.0, 15.0, 20.0]
    waypoint_offsets: [[0.0, 0.0, 0.0], [1.2, 0.4, 0.0], [2.4, -0.3, 0.0], [3.6, 0.3, 0.05], [4.5, 0.0, 0.0]]
  random:
    num_obstacles_min: 2
    num_obstacles_max: 5
    box_fraction: 0.5
    radius_min: 0.15
    radius_max: 0.35
    box_side_min: 0.3
    box_side_max: 0.8
    lateral_spread: 1.0
    along_min: 0.2
    along_max: 0.7
    start_clearance: 0.4
    start_xy_jitter: 0.3
    start_heading_jitter: 0.2
    target_xy_jitter: 0.3
    target_yaw_jitter: 0.2
    pointing_jitter: 0.05
    candidates: 8

controller:
  name: covg_mpc
  horizon: 8                                    # paper: H = 8
  q_track: [1.5, 1.5, 1.5, 1.5, 1.5, 1.5, 1.5, 1.5]  # paper: Q_s = 1.5 I
  q_theta: 1.0                                  # paper: Q_theta = 1.0
  r: [0.1, 0.15, 0.05, 0.05]                    # paper: R = diag(0.1, 0.15, 0.05, 0.05)
  s: [0.05, 0.05, 0.05, 0.05]                   # paper: S = 0.05 I
  gain_k: 15.0              # ours: K dt = 0.3 at 50 Hz (D8); 1/s lags the moving marker by ~15 px, 5/s by ~3 px
  alpha: 2.0
  mu: 0.0
  lambda_g: 0.001
  lambda_b: 0.001
  pixel_scale: 350.0
  border_band_px: 60.0
  border_gain: 2.0
  unreliable_weight: 0.05
  corridor_speed_limit: true
  vicg:
    s_v: 1.5                # paper
    k_a: 0.5                # paper
    k_vicg: 1.2             # paper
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
    gamma: 0.98             # paper
    alpha_td: 0.01          # paper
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
    z_init: 2.0
    z_min: 0.2
    z_max: 15.0
    gain: 0.5
    min_excitation: 0.001

sim:
  dt: 0.02                  # paper: 50 Hz
  steps: 1000               # 20 s
  pixel_noise_std: 0.5      # ours: 0.5 px feature noise
  seed: 0
  success_px: 10.0
  success_hold: 1.0
  stall_time: 5.0
  stall_speed: 0.02
  lost_time: 1.0
  goal_radius: 1.0
  end_on_success: false          # the marker keeps moving: track to the end
  chunk_size: 256
  batching: map             # lax.map(batch_size=map_batch) inside a chunk: ~2x vmap for the QP here (bench_qp)
  map_batch: 8
  segment_s: 2.0            # a chunk runs in 2 s segments: progress within the chunk, stop once all its episodes ended
