# @package _global_
# "Ours Fixed Offset" (§IV-B): kinematic-reference rewards, fixed nominal offset (the default pose).
# Nothing of q_off(z_b*) = IK(z_b*) reaches the policy, its resets (the default pose at its own
# height) or its rewards (stand-still and hip deviation use the default pose); the reference's
# q_ref, stance schedule and swing heights do (that is this variant's reference). docs/ablation.md.
variant:
  name: fixed_offset_ref
  # Table II's value, not yet tuned: the paper raises it "when necessary" so that the commanded height
  # is followed. How to tune it, and a static probe of why a fixed offset may need it: docs/ablation.md.
  base_height_weight: 2.0
env:
  actions: {offset: fixed}
  reference: {enabled: true}
reward:
  terms:
    base_height_tracking: {weight: "${variant.base_height_weight}"}
