# @package _global_
# The default recipe: omni (conf/recipe/omni.yaml, issue #17) plus the box task (issue #18 item 5). The task's
# pick-carry-place motions (squat and reach, lift, waist swing or walk with the box, stop, squat and place) are part
# of the upper-body curriculum, and a 2-10 kg box is on the hands while a motion holds it (docs/task.md, "Training
# the locomotion policy for the task"). This is the recipe to train and ship; `recipe=omni` is the same without
# the task (the A/B of issue #17), `recipe=paper` the 2026-12-14 setup.
defaults:
  - omni
  - _self_
recipe:
  name: omni_task
env:
  upper_body_curriculum:
    task_motion:
      probability: 0.05  # per 1 s interval: 35 % of the world-time in a motion, 23 % holding the box
      min_rho: 0.3       # once the random upper-body targets have grown
randomization:
  carried_box:
    enabled: true
    fraction: 0.8        # worlds with a box; it is on the hands only while a task motion holds it
    mass: [2.0, 10.0]    # kg, the task's trial range (lalo.task.scene.TrialConfig.sample)
