# No domain randomization (deployment / evaluation comparisons): `randomization=none`.
# Nominal model (robot.yaml / MJCF values), PD and torque factors 1, joint offsets 0,
# zero action and observation latency, no pushes. Every row keeps its Table III settings with
# `enabled: false`, so one row can be turned back on (or changed) from the command line:
#   randomization=none randomization.ground_friction.enabled=true
#   randomization=none randomization.pushes.enabled=true randomization.push_lin_vel_xy.enabled=true
# The critic's privileged vector keeps its size (52) and normalization.

enabled: true
max_latency_ms: 50.0

pushes: {enabled: false, interval_s: [8.0, 12.0], active_s: 1.0}

# Ground Friction
ground_friction: {range: [0.1, 3.0], unit: "-", operator: absolute, sampled: startup, enabled: false}

# Restitution Coefficient
restitution: {range: [0.0, 1.0], unit: "-", operator: absolute, sampled: startup, enabled: false, min_damping_ratio: 0.2}

# External Push Velocity (XY)
push_lin_vel_xy: {range: [-0.5, 0.5], unit: m/s, operator: additive, sampled: interval, enabled: false}

# External Push Angular Velocity
push_ang_vel: {range: [0.0, 0.6], unit: rad/s, operator: additive, sampled: interval, enabled: false}

# Base Mass Offset
base_mass_offset: {range: [-5.0, 10.0], unit: kg, operator: additive, sampled: startup, enabled: false}

# Hand Mass Offset
hand_mass_offset: {range: [-0.1, 0.3], unit: kg, operator: additive, sampled: startup, enabled: false}

# Base CoM Offset
base_com_offset: {range: [-0.03, 0.03], unit: m, operator: additive, sampled: startup, enabled: false}

# Link Mass Scaling
link_mass_scaling: {range: [0.8, 1.0], unit: "-", operator: scaling, sampled: startup, enabled: false}

# Joint Position Offset
joint_pos_offset: {range: [-0.05, 0.05], unit: rad, operator: additive, sampled: reset, enabled: false}

# Joint Friction
joint_friction: {range: [0.01, 1.15], unit: "-", operator: absolute, sampled: startup, enabled: false}

# Joint Armature
joint_armature: {range: [0.008, 0.06], unit: "-", operator: absolute, sampled: startup, enabled: false}

# PD Factors
pd_factors: {range: [0.9, 1.1], unit: "-", operator: scaling, sampled: reset, enabled: false, per_joint: true}

# Torque Output Scaling
torque_scaling: {range: [0.8, 1.2], unit: "-", operator: scaling, sampled: reset, enabled: false, per_joint: true}

# Action Latency
action_latency: {range: [10.0, 50.0], unit: ms, operator: absolute, sampled: reset, enabled: false}

# Motor/IMU Observation Latency
obs_latency: {range: [10.0, 50.0], unit: ms, operator: absolute, sampled: reset, enabled: false}
