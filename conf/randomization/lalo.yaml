# Table III of the LALO paper ("Overview of Domain Randomization"), one entry per row in the
# table's order. Loaded by Hydra as config group `randomization` (plain YAML only);
# `randomization=none` selects none.yaml (everything off) for deployment-style evaluation.
#
# Each row: `range: [lo, hi]` (uniform), `unit`, `operator`, `sampled`, `enabled`.
#   operator: absolute  the sample is the value (Table III "--")
#             additive  nominal + sample
#             scaling   nominal * sample
#   sampled:  startup   once per world when the env starts (model fields; then set_const)
#             reset     per episode, for the worlds being reset
#             interval  by the push timer (`pushes` below)
# Command-line examples:
#   randomization.ground_friction.range=[0.5,1.5]
#   randomization.base_mass_offset.enabled=false
#   randomization.pushes.interval_s=[4.0,6.0]
#   randomization.enabled=false                      (all rows and pushes off)
# Implementation (one declaration per row): src/lalo/env/randomization_table.py; docs/randomization.md.

enabled: true
max_latency_ms: 50.0          # longest latency the env's delay buffers hold (25 physics steps at 2 ms)

# Randomization curriculum (ours, not in the paper; enabled: false = the fixed Table III throughout).
# Each world has a level l in [0, 1] that blends its per-episode and push rows (push velocities,
# joint offset, PD and torque factors, both latencies) from nominal (l = 0: zero offsets and pushes,
# factors 1, 10 ms latency) to the table's draws (l = 1). Like legged_gym's terrain levels, a
# world's l moves when its episode ends: +level_step if it lasted the full 20 s with a mean lin-vel
# tracking kernel exp(-4 e^2) >= success_ratio (a walker within 0.15 m/s: 0.91; standing through
# every command: ~0.66), -level_step if it fell. Startup rows (friction, masses, ...) always use the
# full table; lalo-eval always uses l = 1.
curriculum:
  enabled: true
  level_init: 0.0
  level_step: 0.25
  success_ratio: 0.7

# Carried box (ours, not in Table III, whose hand mass offset is only [-0.1, 0.3] kg): in `fraction`
# of the worlds (drawn at startup, like the mass rows) a box of U[mass] kg hangs between the hands,
# half on each paddle, on top of the Hand Mass Offset row; the critic sees the total extra hand mass.
# Off here, as in the paper; `randomization.carried_box.enabled=true` trains for §IV-D's 5 kg boxes.
# lalo-eval turns it off (its payload sweep sets the box per world).
carried_box:
  enabled: false
  fraction: 0.5
  mass: [0.0, 6.0]

pushes:
  enabled: true
  interval_s: [8.0, 12.0]     # per world: next push U[8, 12] s after the last one (or the episode start)
  active_s: 1.0               # push_active (critic) for 1 s after a push

# Ground Friction
ground_friction:
  range: [0.1, 3.0]
  unit: "-"
  operator: absolute          # floor + robot contact geoms slide friction = sample (pair max = sample)
  sampled: startup
  enabled: true

# Restitution Coefficient
restitution:
  range: [0.0, 1.0]
  unit: "-"
  operator: absolute          # e -> contact damping ratio zeta = -ln e / sqrt(pi^2 + ln^2 e) (geom_solref[1])
  sampled: startup
  enabled: true
  min_damping_ratio: 0.2      # zeta clamp for stability at dt = 2 ms: effective e <= 0.53

# External Push Velocity (XY)
push_lin_vel_xy:
  range: [-0.5, 0.5]
  unit: m/s
  operator: additive          # U[lo, hi] per axis, added to the base world-frame vx, vy
  sampled: interval
  enabled: true

# External Push Angular Velocity
push_ang_vel:
  range: [0.0, 0.6]
  unit: rad/s
  operator: additive          # magnitude U[lo, hi] about a uniformly random axis (base frame)
  sampled: interval
  enabled: true

# Base Mass Offset
base_mass_offset:
  range: [-5.0, 10.0]
  unit: kg
  operator: additive          # pelvis mass (6 kg) + sample; inertia scaled with the mass
  sampled: startup
  enabled: true

# Hand Mass Offset
hand_mass_offset:
  range: [-0.1, 0.3]
  unit: kg
  operator: additive          # each paddle (0.8 kg) + its own sample
  sampled: startup
  enabled: true

# Base CoM Offset
base_com_offset:
  range: [-0.03, 0.03]
  unit: m
  operator: additive          # pelvis body_ipos + U[lo, hi] per axis
  sampled: startup
  enabled: true

# Link Mass Scaling
link_mass_scaling:
  range: [0.8, 1.0]
  unit: "-"
  operator: scaling           # every other robot body, one factor per link; inertia scaled too
  sampled: startup
  enabled: true

# Joint Position Offset
joint_pos_offset:
  range: [-0.05, 0.05]
  unit: rad
  operator: additive          # per joint motor zero offset: the env adds it to the PD target
  sampled: reset
  enabled: true

# Joint Friction
joint_friction:
  range: [0.01, 1.15]
  unit: "-"
  operator: absolute          # dof_frictionloss (Nm) per joint, all 27 joints
  sampled: startup
  enabled: true

# Joint Armature
joint_armature:
  range: [0.008, 0.06]
  unit: "-"
  operator: absolute          # dof_armature (kg m^2) per joint; replaces robot.yaml's values
  sampled: startup
  enabled: true

# PD Factors
pd_factors:
  range: [0.9, 1.1]
  unit: "-"
  operator: scaling           # kp and kd factors sampled separately
  sampled: reset
  enabled: true
  per_joint: true             # one factor per joint (false: one per world)

# Torque Output Scaling
torque_scaling:
  range: [0.8, 1.2]
  unit: "-"
  operator: scaling           # scales the PD torque (gainprm/biasprm); effort limit unchanged
  sampled: reset
  enabled: true
  per_joint: true

# Action Latency
action_latency:
  range: [10.0, 50.0]
  unit: ms
  operator: absolute          # integer physics steps: 5..25 at dt = 2 ms (Randomizer.action_delay)
  sampled: reset
  enabled: true

# Motor/IMU Observation Latency
obs_latency:
  range: [10.0, 50.0]
  unit: ms
  operator: absolute          # integer physics steps: 5..25 at dt = 2 ms (Randomizer.obs_delay)
  sampled: reset
  enabled: true
