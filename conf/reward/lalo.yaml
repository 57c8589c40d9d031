# Table II of the LALO paper ("Reward terms and weights used for training"), one entry per
# row in the table's order. Loaded by Hydra as config group `reward` (plain YAML only).
#
#   r_t = sum_i  weight_i * dt * r_i          (dt = policy step = 0.01 s; total not clipped)
#
# scale_by_dt: every weight is multiplied by the policy dt, as legged_gym / humanoid-gym do,
# so the weights below are per-second magnitudes and match the paper's numbers; the per-step
# reward is weight * 0.01 * r_i. Set false to apply the weights as-is.
#
# Each term: `weight` (mu_i), `enabled` (false = not computed), then its parameters with the
# paper's constants. weight 0 also disables a term. Command-line examples:
#   reward.terms.foot_slip.weight=-0.5
#   reward.terms.collision.enabled=false
#   reward.terms.contact_force.max_force=900
#   reward.terms.torque.joints=all
# Floats need a dot before an exponent (1.0e-5, not 1e-5: YAML 1.1 reads that as a string).
# Implementation and interpretations: src/lalo/env/rewards.py, docs/rewards.md.

scale_by_dt: true

terms:
  # exp(-4 ||[vx, vy] - [vx*, vy*]||^2)
  lin_vel_tracking:
    weight: 1.2
    enabled: true
    sigma: 4.0

  # exp(-4 (wz - wz*)^2)
  ang_vel_tracking:
    weight: 1.1
    enabled: true
    sigma: 4.0

  # exp(-50 |h_b,rel - h_b,rel*|)    h* = command z_b*
  base_height_tracking:
    weight: 2.0
    enabled: true
    sigma: 50.0

  # r_ls(vx, vx*) * I(|vx*| > 0.1)
  # r_ls per humanoid-gym: |vx| < 0.5|vx*| -> -1, |vx| > 1.2|vx*| -> 0, else +1.2,
  # sign(vx) != sign(vx*) -> -2.
  low_speed_consistency:
    weight: 0.2
    enabled: true
    slow_ratio: 0.5
    fast_ratio: 1.2
    command_threshold: 0.1

  # exp(-10 ||g_proj,xy||)
  orientation:
    weight: 1.0
    enabled: true
    sigma: 10.0

  # 0.5 (exp(-10 vz^2) + exp(-5 ||w_xy||))
  velocity_mismatch:
    weight: 0.5
    enabled: true
    lin_sigma: 10.0
    ang_sigma: 5.0

  # exp(-||dv_root||)    dv_root = root velocity change over one policy step (not / dt)
  base_acceleration:
    weight: 0.2
    enabled: true
    sigma: 1.0

  # 0.5 sum_f (I[c_f = s_f] - 0.5 I[c_f != s_f])    c_f = F_z,f > 5 N, s_f = reference stance
  feet_contact_consistency:
    weight: 1.2
    enabled: true
    force_threshold: 5.0

  # exp(-2 ||q_leg - q_leg^ref||)
  joint_imitation:
    weight: 1.0
    enabled: true
    sigma: 2.0

  # printed: sum_f I(h_f^ref - h_f < 0.008)  (would count any foot above its reference)
  # ours:    sum_f I(|h_f^ref - h_f| < 0.008) over swing feet (not in reference stance)
  foot_height_tracking:
    weight: 1.0
    enabled: true
    tolerance: 0.008

  # sum_f ||v_foot,f^xy|| I[F_z,f > 1]
  foot_slip:
    weight: -0.25
    enabled: true
    force_threshold: 1.0

  # I(exists f: ||F_xy,f|| > 3 |F_z,f|)
  foot_stumble:
    weight: -1.5
    enabled: true
    ratio: 3.0

  # sum_f (||F_f|| - F_max)_+    F_max not given in the paper: 1100 N ~ 1.5 x robot weight (74 kg, 726 N);
  # a foot in single support carries the whole weight, so F_max must lie above it
  contact_force:
    weight: -0.005
    enabled: true
    max_force: 1100.0

  # printed: sum_f min(v_z,f, 0) max(F_z,f - 50, 0)  (<= 0: a negative weight would reward impacts)
  # ours:    sum_f |min(v_z,f, 0)| max(F_z,f - 50, 0)
  contact_momentum:
    weight: -0.005
    enabled: true
    force_threshold: 50.0

  # exp(-50 delta_hip) - 0.01 ||q_leg - q_leg^0||
  # delta_hip = sum over hip roll/yaw (both legs) of clip(|q_j - q_j^0| - 0.1, 0, inf);
  # q^0 = the height-conditioned offset the actions are added to.
  hip_deviation:
    weight: 0.5
    enabled: true
    sigma: 50.0
    deadband: 0.1
    norm_coef: 0.01
    yaw_from_reference: false  # ours: hip yaw measured from q_ref's (env.reference.turn_with_hip_yaw); omni recipes

  # ||a_t - a_{t-1}||^2 + ||a_t + a_{t-2} - 2 a_{t-1}||^2
  action_smoothness:
    weight: -0.02
    enabled: true

  # ||tau||^2    (joints: legs = the 12 joints the policy drives | all = 27)
  torque:
    weight: -1.0e-5
    enabled: true
    joints: legs

  # ||qdot||^2
  joint_vel:
    weight: -1.0e-4
    enabled: true
    joints: legs

  # ||(qdot_t - qdot_{t-1}) / dt||^2    dt = policy step
  joint_acc:
    weight: -1.0e-7
    enabled: true
    joints: legs

  # sum_j (|qdot_j| - k_v qdot_j^max)_+    k_v not given: 0.9 (humanoid-gym)
  joint_vel_limit:
    weight: -0.1
    enabled: true
    soft_ratio: 0.9
    joints: legs

  # sum_j (|tau_j| - k_tau tau_j^max)_+    k_tau not given: 0.9 (humanoid-gym)
  torque_limit:
    weight: -0.1
    enabled: true
    soft_ratio: 0.9
    joints: legs

  # sum_j ((q_j - q_j^max)_+ + (q_j^min - q_j)_+)    soft_ratio < 1 shrinks the range about its middle
  joint_pos_limit:
    weight: -2.0
    enabled: true
    soft_ratio: 1.0
    joints: legs

  # printed: sum_j |q_j - q_j^stand| + I(|z - h_cmd| < 0.01)  (with weight -3 the added
  #          indicator would penalise good height tracking)
  # ours:    I[stand-still mode] * I(|h_b,rel - z_b*| < 0.01) * sum_legs |q_j - q_j^stand|
  #          the indicator is a gate: the robot may first reach the commanded height, then it
  #          is held at the stand pose q_off(z*) (the default pose in the fixed-offset variants).
  #          height_tolerance: null = no height gate.
  stand_still:
    weight: -3.0
    enabled: true
    height_tolerance: 0.01

  # sum I[undesired contact]    (count of non-foot bodies in contact)
  collision:
    weight: -1.0
    enabled: true

  # ---- ours, beyond Table II (off here; conf/recipe/omni.yaml turns them on) ----
  # 0.5 (exp(-sigma ||e_xy||) + exp(-sigma |e_wz|)) - linear (||e_xy|| + |e_wz|)   (humanoid-gym's track_vel_hard)
  vel_tracking_hard:
    weight: 0.5
    enabled: false
    sigma: 10.0
    linear: 0.2
