seed: 1
device: auto
num_envs: 8192
max_iterations: 100000
max_wall_s: 410.0
save_interval: 50
resume: null
export: true
console: full
profile_iterations: 0
run_name: lalo_s1
env:
  robot: tiangong2pro
  scene: flat
  sim:
    num_worlds: 8192
    device: auto
    decimation: 5
    nconmax: 32
    njmax: 160
    use_graph: true
    graph_step: true
    deterministic: false
    batched_fields:
    - geom_friction
    - geom_solref
    - body_mass
    - body_ipos
    - body_inertia
    - dof_armature
    - dof_frictionloss
    - actuator_gainprm
    - actuator_biasprm
    - body_subtreemass
    - body_invweight0
    - dof_invweight0
  commands:
    resample_interval_s:
    - 4.0
    - 8.0
    lin_vel_x:
    - -0.6
    - 1.0
    lin_vel_y:
    - -0.4
    - 0.4
    ang_vel_z:
    - -0.8
    - 0.8
    walk_height:
    - 0.8
    - 0.93
    squat_height:
    - 0.6
    - 0.93
    stand_height: 0.891
    mode_probs:
      walk: 0.75
      stand: 0.1
      squat: 0.15
    zero_threshold: 0.1
    walk_mix:
      omni: 0.5
      sagittal: 0.15
      lateral: 0.15
      turn: 0.1
      in_place: 0.1
    step_in_place: true
    height_rate: 0.5
  actions:
    offset: ik
    scale: 0.25
    clip: 10.0
  observations:
    noise: true
    noise_projected_gravity: 0.05
    noise_ang_vel: 0.1
    noise_joint_pos: 0.02
    noise_joint_vel: 0.5
    history_length: 6
  terminations:
    episode_length_s: 20.0
    min_base_height: 0.4
    max_tilt: 0.8
    contact_sensors:
    - undesired_pelvis
    - undesired_torso
    max_base_speed: 10.0
    max_base_ang_speed: 50.0
    max_base_height: 3.0
  upper_body_curriculum:
    mode: curriculum
    interval_s: 1.0
    rho_init: 0.0
    rho_step: 0.05
    success_ratio: 0.8
    update_interval_steps: 24
    task_motion:
      probability: 0.05
      min_rho: 0.3
      carries:
      - waist
      - walk
      pick_heights:
      - 0.55
      - 0.65
      - 0.85
      - 0.95
      - 1.05
      place_heights:
      - 0.93
      - 0.8
      - 0.68
      pick_offset:
      - 0.03
      - 0.05
      - 8.0
      side_offset: 0.56
      nominal_mass: 5.0
      speed_scale: 1.0
      approach_s: 2.0
      carry_s: 6.0
      blend_s: 1.0
      load_ramp_s: 0.3
      gravity_compensation: true
  reference:
    enabled: true
    cycle_time: 0.64
    clearance: 0.08
    double_support: 0.1
reward:
  scale_by_dt: true
  terms:
    lin_vel_tracking:
      weight: 1.2
      enabled: true
      sigma: 4.0
    ang_vel_tracking:
      weight: 1.1
      enabled: true
      sigma: 4.0
    base_height_tracking:
      weight: 2.0
      enabled: true
      sigma: 50.0
    low_speed_consistency:
      weight: 0.2
      enabled: true
      slow_ratio: 0.5
      fast_ratio: 1.2
      command_threshold: 0.1
    orientation:
      weight: 1.0
      enabled: true
      sigma: 10.0
    velocity_mismatch:
      weight: 0.5
      enabled: true
      lin_sigma: 10.0
      ang_sigma: 5.0
    base_acceleration:
      weight: 0.2
      enabled: true
      sigma: 1.0
    feet_contact_consistency:
      weight: 1.2
      enabled: true
      force_threshold: 5.0
    joint_imitation:
      weight: 1.0
      enabled: true
      sigma: 2.0
    foot_height_tracking:
      weight: 1.0
      enabled: true
      tolerance: 0.008
    foot_slip:
      weight: -0.25
      enabled: true
      force_threshold: 1.0
    foot_stumble:
      weight: -1.5
      enabled: true
      ratio: 3.0
    contact_force:
      weight: -0.005
      enabled: true
      max_force: 1100.0
    contact_momentum:
      weight: -0.005
      enabled: true
      force_threshold: 50.0
    hip_deviation:
      weight: 0.5
      enabled: true
      sigma: 50.0
      deadband: 0.1
      norm_coef: 0.01
    action_smoothness:
      weight: -0.02
      enabled: true
    torque:
      weight: -1.0e-05
      enabled: true
      joints: legs
    joint_vel:
      weight: -0.0001
      enabled: true
      joints: legs
    joint_acc:
      weight: -1.0e-07
      enabled: true
      joints: legs
    joint_vel_limit:
      weight: -0.1
      enabled: true
      soft_ratio: 0.9
      joints: legs
    torque_limit:
      weight: -0.1
      enabled: true
      soft_ratio: 0.9
      joints: legs
    joint_pos_limit:
      weight: -2.0
      enabled: true
      soft_ratio: 1.0
      joints: legs
    stand_still:
      weight: -3.0
      enabled: true
      height_tolerance: 0.01
    collision:
      weight: -1.0
      enabled: true
    vel_tracking_hard:
      weight: 1.0
      enabled: true
      sigma: 10.0
      linear: 0.2
randomization:
  enabled: true
  max_latency_ms: 50.0
  curriculum:
    enabled: true
    level_init: 0.0
    level_step: 0.25
    success_ratio: 0.7
  pushes:
    enabled: true
    interval_s:
    - 8.0
    - 12.0
    active_s: 1.0
  ground_friction:
    range:
    - 0.1
    - 3.0
    enabled: true
    operator: absolute
    sampled: startup
    unit: '-'
  restitution:
    range:
    - 0.0
    - 1.0
    enabled: true
    operator: absolute
    sampled: startup
    unit: '-'
    min_damping_ratio: 0.2
  push_lin_vel_xy:
    range:
    - -0.5
    - 0.5
    enabled: true
    operator: additive
    sampled: interval
    unit: m/s
  push_ang_vel:
    range:
    - 0.0
    - 0.6
    enabled: true
    operator: additive
    sampled: interval
    unit: rad/s
  base_mass_offset:
    range:
    - -5.0
    - 10.0
    enabled: true
    operator: additive
    sampled: startup
    unit: kg
  hand_mass_offset:
    range:
    - -0.1
    - 0.3
    enabled: true
    operator: additive
    sampled: startup
    unit: kg
  base_com_offset:
    range:
    - -0.03
    - 0.03
    enabled: true
    operator: additive
    sampled: startup
    unit: m
  link_mass_scaling:
    range:
    - 0.8
    - 1.0
    enabled: true
    operator: scaling
    sampled: startup
    unit: '-'
  joint_pos_offset:
    range:
    - -0.05
    - 0.05
    enabled: true
    operator: additive
    sampled: reset
    unit: rad
  joint_friction:
    range:
    - 0.01
    - 1.15
    enabled: true
    operator: absolute
    sampled: startup
    unit: '-'
  joint_armature:
    range:
    - 0.008
    - 0.06
    enabled: true
    operator: absolute
    sampled: startup
    unit: '-'
  pd_factors:
    range:
    - 0.9
    - 1.1
    enabled: true
    operator: scaling
    sampled: reset
    unit: '-'
    per_joint: true
  torque_scaling:
    range:
    - 0.8
    - 1.2
    enabled: true
    operator: scaling
    sampled: reset
    unit: '-'
    per_joint: true
  action_latency:
    range:
    - 10.0
    - 50.0
    enabled: true
    operator: absolute
    sampled: reset
    unit: ms
  obs_latency:
    range:
    - 10.0
    - 50.0
    enabled: true
    operator: absolute
    sampled: reset
    unit: ms
  carried_box:
    enabled: true
    fraction: 0.8
    mass:
    - 2.0
    - 10.0
agent:
  num_steps_per_env: 24
  num_mini_batches: 4
  init_std: 1.0
  algorithm:
    value_loss_coef: 1.0
    num_learning_epochs: 5
    clip_param: 0.2
    entropy_coef: 0.01
    gamma: 0.99
    lam: 0.95
    desired_kl: 0.01
    learning_rate: 0.001
    schedule: adaptive
    max_grad_norm: 1.0
    use_clipped_value_loss: true
    normalize_advantage_per_mini_batch: false
    optimizer: adam
    graph_update: true
  collapse_guard:
    enabled: true
    drop_ratio: 0.5
    patience: 3
    window: 200
    warmup: 50
    arm_fraction: 0.25
    healthy_ratio: 0.8
    max_rollbacks: 3
    lr_factor: 0.5
    max_loss: 10000000000.0
  actor:
    hidden_dims:
    - 512
    - 256
    - 256
    activation: elu
    obs_normalization: true
  critic:
    hidden_dims:
    - 512
    - 256
    - 256
    activation: elu
    obs_normalization: true
  estimator:
    history_length: 6
    encoder_hidden_dims:
    - 256
    - 256
    target_hidden_dims:
    - 256
    - 256
    activation: elu
    latent_dim: 32
    num_prototypes: 64
    temperature: 3.0
    sinkhorn_eps: 0.05
    sinkhorn_iters: 3
    swap_reduction: mean
    vel_loss_coef: 1.0
    height_loss_coef: 1.0
    swap_loss_coef: 1.0
    learning_rate: 0.001
    max_grad_norm: 10.0
    lr_follows_ppo: false
    obs_normalization: true
variant:
  name: lalo
  base_height_weight: 2.0
recipe:
  name: omni_task
