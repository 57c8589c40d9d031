# @package _global_
# "Ours" (§IV-B): height-conditioned IK offset q_off(z_b*) + kinematic-reference rewards.
# The variants differ only in env.actions.offset, env.reference.enabled, the reference reward rows
# that need the reference, and the base-height weight the paper allows to differ (docs/ablation.md).
variant:
  name: lalo
  base_height_weight: 2.0   # Table II; the weight of reward.terms.base_height_tracking in this variant
env:
  actions: {offset: ik}
  reference: {enabled: true}
reward:
  terms:
    base_height_tracking: {weight: "${variant.base_height_weight}"}
