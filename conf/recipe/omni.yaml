# @package _global_
# The omnidirectional recipe (ours; issue #17): the wanted gait is the best-paid behaviour for every command
# class (python -m lalo.eval.reward_landscape; tests/eval/test_reward_landscape.py checks it).
# - the walk mode steps in place at a zero command (humanoid-gym, TienKung-Lab), stand and squat are the modes
#   that stand, told apart by the phase features (0, 0);
# - more pure lateral, turn-in-place and in-place commands, fewer standing ones;
# - a sharp velocity-tracking term on top of Table II's flat kernels (humanoid-gym's track_vel_hard);
# - more exploration (mjlab's entropy coefficient);
# - the box task (issue #18 item 5): its pick-carry-place motions in the upper-body curriculum, with boxes of
#   2-10 kg on the hands while a motion holds one (docs/task.md, "Training the locomotion policy for the task").
recipe:
  name: omni
env:
  commands:
    mode_probs: {walk: 0.75, stand: 0.1, squat: 0.15}
    walk_mix: {omni: 0.5, sagittal: 0.15, lateral: 0.15, turn: 0.1, in_place: 0.1}
    step_in_place: true
  curriculum:
    task_motion:
      probability: 0.05  # per 1 s interval: ~40 % of the time in a task motion, ~25 % holding a box (docs/task.md)
      min_rho: 0.3       # once the random upper-body targets have grown
randomization:
  carried_box:
    enabled: true
    fraction: 0.8        # worlds with a box; it is on the hands only while a task motion holds it
    mass: [2.0, 10.0]    # kg, the task's trial range (lalo.task.scene.TrialConfig.sample)
reward:
  terms:
    vel_tracking_hard: {enabled: true, weight: 1.0}
agent:
  algorithm:
    entropy_coef: 0.01
