# @package _global_
# The omnidirectional recipe (ours; issue #17): the wanted gait is the best-paid behaviour for every command
# class (python -m lalo.eval.reward_landscape; tests/eval/test_reward_landscape.py checks it).
# - the walk mode steps in place at a zero command (humanoid-gym, TienKung-Lab), stand and squat are the modes
#   that stand, told apart by the phase features (0, 0);
# - more pure lateral, turn-in-place and in-place commands, fewer standing ones;
# - a sharp velocity-tracking term on top of Table II's flat kernels (humanoid-gym's track_vel_hard);
# - more exploration (mjlab's entropy coefficient).
recipe:
  name: omni
env:
  commands:
    mode_probs: {walk: 0.75, stand: 0.1, squat: 0.15}
    walk_mix: {omni: 0.5, sagittal: 0.15, lateral: 0.15, turn: 0.1, in_place: 0.1}
    step_in_place: true
reward:
  terms:
    vel_tracking_hard: {enabled: true, weight: 1.0}
agent:
  algorithm:
    entropy_coef: 0.01
