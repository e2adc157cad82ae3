rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    covg.Z_star: '[2.239938893586695, 2.2399388938212637, 3.8150753685908465, 3.8150753688254153]'
    covg.config: "camera:\n  fx: 400.0\n  fy: 400.0\n  cx: 320.0\n  cy: 240.0\n  width:
      640\n  height: 480\n  border_px: 20.0\n  min_depth: 0.05\n  interaction: current\n\
      robot:\n  radius: 0.3\n  safety_buffer: 0.15\n  pan_offset:\n  - 0.1\n  - 0.0\n\
      \  - 0.45\n  tilt_offset:\n  - 0.0\n  - 0.0\n  - 0.05\n  camera_offset:\n  -
      0.04\n  - 0.0\n  - 0.02\n  v_min: 0.0\n  v_max: 0.8\n  omega_max: 1.0\n  pan_rate_max:
      1.5\n  tilt_rate_max: 1.5\n  pan_min: -2.6\n  pan_max: 2.6\n  tilt_min: -1.2\n\
      \  tilt_max: 0.8\n  accel_max:\n  - 1.5\n  - 3.0\n  - 6.0\n  - 6.0\nlidar:\n\
      \  fov_deg: 180.0\n  num_beams: 181\n  max_range: 8.0\n  range_noise_std: 0.0\n\
      \  offset_x: 0.0\n  corridor_half_width: 0.45\nscene:\n  target_points:\n  -
      - 6.0\n    - 6.0\n    - 4.0\n    - 4.0\n  - - 6.0\n    - 4.0\n    - 6.0\n  \
      \  - 4.0\n  - - 2.0\n    - 2.0\n    - 1.0\n    - 1.0\n  start_state:\n  - 12.0\n\
      \  - 1.0\n  - 2.42\n  - 0.0\n  - 0.0\n  desired_state:\n  - 8.0\n  - 5.0\n \
      \ - 3.14159265\n  - 0.0\n  - 0.0\n  point_gimbal_at_target: true\n  max_obstacles:
      8\n  max_vertices: 8\n  obstacles:\n  - kind: box\n    center:\n    - 10.0\n\
      \    - 3.0\n    radius: 0.0\n    size:\n    - 2.4\n    - 0.3\n    yaw: 0.85\n\
      \    vertices: []\n  - kind: box\n    center:\n    - 9.55\n    - 1.7\n    radius:
      0.0\n    size:\n    - 0.3\n    - 1.2\n    yaw: 0.85\n    vertices: []\n  - kind:
      box\n    center:\n    - 7.9\n    - 2.0\n    radius: 0.0\n    size:\n    - 0.25\n\
      \    - 1.4\n    yaw: 0.0\n    vertices: []\n  - kind: box\n    center:\n   \
      \ - 8.4\n    - 1.3\n    radius: 0.0\n    size:\n    - 1.0\n    - 0.25\n    yaw:
      0.0\n    vertices: []\n  - kind: box\n    center:\n    - 8.4\n    - 2.7\n  \
      \  radius: 0.0\n    size:\n    - 1.0\n    - 0.25\n    yaw: 0.0\n    vertices:
      []\n  - kind: circle\n    center:\n    - 10.6\n    - 5.4\n    radius: 0.35\n\
      \    size:\n    - 0.0\n    - 0.0\n    yaw: 0.0\n    vertices: []\n  - kind:
      circle\n    center:\n    - 11.0\n    - 0.2\n    radius: 0.3\n    size:\n   \
      \ - 0.0\n    - 0.0\n    yaw: 0.0\n    vertices: []\n  motion:\n    velocity:\n\
      \    - 0.0\n    - 0.0\n    - 0.0\n    waypoint_times: []\n    waypoint_offsets:
      []\n  random:\n    num_obstacles_min: 2\n    num_obstacles_max: 5\n    box_fraction:
      0.5\n    radius_min: 0.2\n    radius_max: 0.5\n    box_side_min: 0.3\n    box_side_max:
      1.4\n    lateral_spread: 1.5\n    along_min: 0.2\n    along_max: 0.7\n    start_clearance:
      0.4\n    start_xy_jitter: 0.8\n    start_heading_jitter: 0.4\n    target_xy_jitter:
      1.0\n    target_yaw_jitter: 0.3\n    pointing_jitter: 0.05\n    candidates:
      8\ncontroller:\n  name: covg_mpc\n  horizon: 10\n  q_track:\n  - 1.2\n  - 1.2\n\
      \  - 1.2\n  - 1.2\n  - 1.2\n  - 1.2\n  - 1.2\n  - 1.2\n  q_theta: 0.8\n  r:\n\
      \  - 0.1\n  - 0.1\n  - 0.05\n  - 0.05\n  s:\n  - 0.05\n  - 0.05\n  - 0.05\n\
      \  - 0.05\n  gain_k: 1.0\n  alpha: 2.0\n  mu: 0.0\n  lambda_g: 0.001\n  lambda_b:
      0.001\n  pixel_scale: 400.0\n  border_band_px: 60.0\n  border_gain: 2.0\n  unreliable_weight:
      0.05\n  corridor_speed_limit: true\n  vicg:\n    s_v: 1.5\n    k_a: 0.5\n  \
      \  k_vicg: 5.0\n    k_p: 1.0\n    eps: 0.05\n    sector_deg: 70.0\n    sector_ramp_deg:
      15.0\n    kappa_m: 1.0\n    kappa_f: 4.0\n    exp_cap: 2.0\n    obstacle_point_radius:
      0.05\n    center_ramp_deg: 2.0\n    gate_nominal: true\n  guidance:\n    mode:
      goal\n    num_headings: 72\n    margin: 0.05\n    lookahead: 3.0\n    unseen_free:
      0.5\n    w_unseen: 10.0\n    w_block: 5.0\n    w_turn: 0.5\n    w_fov: 5.0\n\
      \    w_short: 10.0\n    min_free: 0.15\n    stop_margin: 0.05\n    k_free: 1.0\n\
      \    k_goal: 1.5\n    near_radius: 1.0\n    arrive_radius: 0.02\n    q_speed:
      2.0\n    base_tracking: 0.0\n    terminal_base_tracking: 0.0\n    goal_iterations:
      3\n    goal_init_iterations: 12\n    goal_accept_px: 5.0\n    use_goal_depth:
      true\n    goal_velocity_tau: 0.5\n    feedforward: 1.0\n    noise_sigmas: 3.0\n\
      \    admissible_goal: true\n    feature_feedforward: 1.0\n  adp:\n    gamma:
      0.98\n    alpha_td: 0.01\n    num_centres: 16\n    p_init: 1.0\n    obstacle_scale:
      1.0\n    enabled: true\n  qp:\n    backend: active_set\n    max_iter: 30\n \
      \   tol: 1.0e-11\n    fov_slack_weight: 10.0\n    fov_slack_linear: 500.0\n\
      \    max_iter_float32: 15\n    loop: fori\n  depth:\n    z_init: 4.0\n    z_min:
      0.2\n    z_max: 20.0\n    gain: 0.5\n    min_excitation: 0.001\n  ibvs:\n  \
      \  gain: 0.5\n    damping: 0.01\n    base_damping: 0.001\n    depth: desired\n\
      \    z_const: 4.0\n  ppc:\n    gain: 0.5\n    rho_inf: 0.05\n    decay: 0.3\n\
      \    damping: 0.01\n    z_hat: 0.0\n    clip: 0.999\n  mpc_hc:\n    sqp_iters:
      2\n    num_points: 12\n    max_point_range: 3.0\n    trust_v: 0.3\n    trust_omega:
      0.6\n  oracle:\n    grid_resolution: 0.1\n    grid_margin: 2.0\n    grid_cells:
      96\n    inflation: 0.05\n    barrier_weight: 200.0\n    source_radius: 1.0\n\
      \    max_iterations: 1200\n    tolerance: 1.0e-05\n    trace_step: 0.5\n   \
      \ lookahead: 0.6\n    gain_heading: 2.5\n    heading_drive: 0.6\n    gain_speed:
      1.0\n    gain_gimbal: 4.0\n    goal_tolerance: 0.03\n  mppi:\n    num_samples:
      256\n    horizon: 20\n    dt: 0.15\n    temperature: 0.2\n    noise_std:\n \
      \   - 0.3\n    - 0.5\n    - 0.1\n    - 0.1\n    noise_knots: 6\n    seed: 0\n\
      \    gimbal_gain: 3.0\n    num_points: 36\n    max_point_range: 4.0\n    w_feature:
      1.0\n    w_terminal: 1.0\n    feature_power: 1.0\n    w_fov: 10.0\n    w_fov_count:
      1.0\n    w_behind: 10.0\n    w_collision: 10000.0\n    w_obstacle: 1.0\n   \
      \ obstacle_margin: 0.4\n    r:\n    - 0.02\n    - 0.02\n    - 0.01\n    - 0.01\n\
      \    s:\n    - 0.01\n    - 0.01\n    - 0.01\n    - 0.01\nsim:\n  dt: 0.05\n\
      \  steps: 600\n  pixel_noise_std: 0.0\n  seed: 0\n  success_px: 10.0\n  success_hold:
      1.0\n  stall_time: 5.0\n  stall_speed: 0.02\n  spin_omega: 0.1\n  blocked_distance:
      0.3\n  lost_time: 1.0\n  goal_radius: 1.0\n  end_on_success: true\n  chunk_size:
      256\n  batching: map\n  map_batch: 8\n  segment_s: 2.0\nfaults:\n  pixel_noise_std:
      0.0\n  feature_dropout_prob: 0.0\n  occlusion_duration: 0.0\n  occlusion_start:
      2.0\n  occlusion_start_jitter: 6.0\n  lidar_dropout_prob: 0.0\n  lidar_spurious_prob:
      0.0\n  lidar_spurious_range:\n  - 0.3\n  - 2.0\n  actuator_delay_steps: 0.0\n\
      \  actuator_gain_error: 0.0\n  wheel_slip: 0.0\n  intrinsics_error: 0.0\n  depth_error:
      0.0\nrobustness:\n  methods:\n  - covg_mpc\n  - mpc_hc\n  - ppc_ibvs\n  - ibvs\n\
      \  kinds:\n  - pixel_noise\n  - feature_dropout\n  - occlusion\n  - lidar_dropout\n\
      \  - lidar_spurious\n  - actuator_delay\n  - actuator_gain\n  - wheel_slip\n\
      \  - intrinsics\n  - depth\n  - combined\n  levels:\n  - 0.0\n  - 0.5\n  - 1.0\n\
      \  - 2.0\n  nominal:\n    pixel_noise_std: 2.0\n    feature_dropout_prob: 0.1\n\
      \    occlusion_duration: 2.0\n    occlusion_start: 2.0\n    occlusion_start_jitter:
      6.0\n    lidar_dropout_prob: 0.1\n    lidar_spurious_prob: 0.01\n    lidar_spurious_range:\n\
      \    - 0.3\n    - 2.0\n    actuator_delay_steps: 1.5\n    actuator_gain_error:
      0.2\n    wheel_slip: 0.2\n    intrinsics_error: 0.1\n    depth_error: 0.3\n\
      \  scenes: 40\n  seed: 1\n  scene_set: random\n  reduced_rate: true\n  steps:
      0\n  params: untrained\n"
    covg.controller: covg_mpc
    covg.dt: '0.05'
    covg.s_star: '[498.5763000480727, 98.2891265897097, 141.42369992641753, 98.28912661868921,
      424.8472078278391, 323.2024708024113, 215.1527922045646, 323.2024708055973]'
    covg.seed: '0'
  duration:
    nanoseconds: 10250000000
  files:
  - duration:
      nanoseconds: 10250000000
    message_count: 1453
    path: paper_sim_bag.mcap
    starting_time:
      nanoseconds_since_epoch: 0
  message_count: 1453
  relative_file_paths:
  - paper_sim_bag.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 0
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 11
    topic_metadata:
      name: /covg/obstacles
      offered_qos_profiles: []
      serialization_format: cdr
      type: visualization_msgs/msg/MarkerArray
      type_description_hash: 
        RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf
  - message_count: 206
    topic_metadata:
      name: /covg/features
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 206
    topic_metadata:
      name: /scan
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/LaserScan
      type_description_hash: 
        RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828
  - message_count: 206
    topic_metadata:
      name: /joint_states
      offered_qos_profiles: []
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 206
    topic_metadata:
      name: /odom
      offered_qos_profiles: []
      serialization_format: cdr
      type: nav_msgs/msg/Odometry
      type_description_hash: 
        RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0
  - message_count: 206
    topic_metadata:
      name: /cmd_vel
      offered_qos_profiles: []
      serialization_format: cdr
      type: geometry_msgs/msg/Twist
      type_description_hash: 
        RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a
  - message_count: 206
    topic_metadata:
      name: /gimbal/rate_cmd
      offered_qos_profiles: []
      serialization_format: cdr
      type: std_msgs/msg/Float64MultiArray
      type_description_hash: 
        RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f
  - message_count: 206
    topic_metadata:
      name: /covg/status
      offered_qos_profiles: []
      serialization_format: cdr
      type: diagnostic_msgs/msg/DiagnosticStatus
      type_description_hash: 
        RIHS01_b0e3e692ea2d54a8af2f4ef1930e81556a2db55216b771f8a7d2724ed47bf0e4
  version: 9
