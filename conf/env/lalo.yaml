# LaloEnv settings (src/lalo/env/config.py documents every field).
robot: tiangong2pro
scene: flat
sim:
  num_worlds: ${num_envs}  # lalo-train's num_envs and device (auto: resolved when training starts)
  device: ${device}
  decimation: 5          # 5 x 2 ms physics steps (PD at 500 Hz) per 10 ms policy step (100 Hz)
  nconmax: 32
  njmax: 160
  use_graph: true        # CUDA graph of the physics decimation loop
  graph_step: true       # CUDA graphs of the torch side of step() (rewards, resets, observations)
  deterministic: false   # bitwise reproducible GPU physics (MuJoCo Warp opt.deterministic; slower)
commands:
  resample_interval_s: [4.0, 8.0]
  lin_vel_x: [-0.6, 1.0]
  lin_vel_y: [-0.4, 0.4]
  ang_vel_z: [-0.8, 0.8]
  walk_height: [0.80, 0.93]
  squat_height: [0.60, 0.93]
  stand_height: 0.891
  mode_probs: {walk: 0.6, stand: 0.15, squat: 0.25}
  zero_threshold: 0.1
  height_rate: 0.5       # m/s: z_b* slews to a new height (null = steps); resets start at z_b*
actions:
  offset: ik             # ik: q_off(z_b*) (ours) | fixed: default pose (set by conf/variant)
  scale: 0.25
  clip: 10.0
observations:           # Table I noise (uniform +-scale)
  noise: true
  noise_projected_gravity: 0.05
  noise_ang_vel: 0.1
  noise_joint_pos: 0.02
  noise_joint_vel: 0.5
  history_length: 6
terminations:
  episode_length_s: 20.0
  min_base_height: 0.40
  max_tilt: 0.8
  contact_sensors: [undesired_pelvis, undesired_torso]
  max_base_speed: 10.0      # m/s; faster = non-physical: reset as a numerical failure, counted
  max_base_ang_speed: 50.0  # rad/s; likewise
  max_base_height: 3.0      # m, pelvis z; likewise
upper_body_curriculum:   # §III-C-2 (HOMIE): random upper-body targets of intensity rho (not randomization.curriculum)
  mode: curriculum       # curriculum (training) | external (manipulation controller) | default
  interval_s: 1.0
  rho_init: 0.0
  rho_step: 0.05
  success_ratio: 0.8
  update_interval_steps: 24
  task_motion:           # the box task's motions in the curriculum (ours, issue #18; lalo.env.task_motions)
    probability: 0.0     # per interval_s, chance a free world starts one; 0 = off (the paper; recipe=omni_task: on)
    min_rho: 0.0         # they start once rho has reached this
    carries: [waist, walk]                    # waist: swing the box onto a side table; walk: walk with it
    pick_heights: [0.55, 0.65, 0.85, 0.95, 1.05]  # m, box centres (pallet layers, rack shelves)
    place_heights: [0.93, 0.80, 0.68]         # m, box centres on the place tables
    pick_offset: [0.03, 0.05, 8.0]            # m, m, deg: where the robot stopped off the pick pose (+, 0, -)
    side_offset: 0.56    # m, the waist carry's side tables beside the pelvis
    nominal_mass: 5.0    # kg the arm IK checks the torques for (the phase machine's)
    speed_scale: 1.0     # x the phase machine's arm and waist speeds
    approach_s: 2.0      # s of sampled commands (the walk to the box) before the pick
    carry_s: 6.0         # s of sampled commands with the box held (carry walk)
    blend_s: 1.0         # s (at least) from the current targets into the motion
    load_ramp_s: 0.3     # s the box takes to come onto / off the hands
    gravity_compensation: true  # targets + static arm torque / kp, as lalo.task.episode sends them
reference:
  enabled: true          # set by conf/variant
  cycle_time: 0.64
  clearance: 0.08        # m: peak swing clearance H of the sole above the ground
  double_support: 0.1
  turn_with_hip_yaw: false  # ours: the soles turn with the yaw command (hip yaw in q_ref); the omni recipes set it
