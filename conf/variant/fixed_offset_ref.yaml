# @package _global_
# "Ours Fixed Offset" (§IV-B): kinematic-reference rewards, fixed nominal offset (default pose).
variant:
  name: fixed_offset_ref
env:
  actions: {offset: fixed}
  reference: {enabled: true}
