# @package _global_
# The omnidirectional recipe (ours; issue #17): the wanted gait is the best-paid behaviour for every command
# class (python -m lalo.eval.reward_landscape; tests/eval/test_reward_landscape.py checks it).
# - the walk mode steps in place at a zero command (humanoid-gym, TienKung-Lab), stand and squat are the modes
#   that stand, told apart by the phase features (0, 0);
# - more pure lateral, turn-in-place and in-place commands, fewer standing ones;
# - a sharp velocity-tracking term on top of Table II's flat kernels (humanoid-gym's track_vel_hard);
# - more exploration (mjlab's entropy coefficient);
# - the reference turns its soles with the yaw command and hip_deviation measures the hip yaw from it: with hip yaw
#   0 in q_ref and the 0.1 rad dead band about 0, a turn in place at 0.6 rad/s (hip yaw +-0.10 rad) lost most of
#   hip_deviation and some joint_imitation, and every policy turned at 0.2-0.36 of the command (docs/recipes.md).
recipe:
  name: omni
env:
  commands:
    mode_probs: {walk: 0.75, stand: 0.1, squat: 0.15}
    walk_mix: {omni: 0.5, sagittal: 0.15, lateral: 0.15, turn: 0.1, in_place: 0.1}
    step_in_place: true
  reference:
    turn_with_hip_yaw: true
reward:
  terms:
    vel_tracking_hard: {enabled: true, weight: 1.0}
    hip_deviation: {yaw_from_reference: true}
agent:
  algorithm:
    entropy_coef: 0.01
