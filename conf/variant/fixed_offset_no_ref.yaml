# @package _global_
# "Fixed Offset w/o Reference" (§IV-B baseline): fixed nominal offset, no kinematic reference:
# the two reference-tracking rows of Table II (joint imitation, foot height tracking) are off.
# The paper allows a per-variant base-height weight; we keep 2.0 unless a sweep shows otherwise.
variant:
  name: fixed_offset_no_ref
env:
  actions: {offset: fixed}
  reference: {enabled: false}
reward:
  terms:
    joint_imitation: {enabled: false}
    foot_height_tracking: {enabled: false}
