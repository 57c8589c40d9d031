# @package _global_
# "Ours" (§IV-B): height-conditioned IK offset q_off(z_b*) + kinematic-reference rewards.
variant:
  name: lalo
env:
  actions: {offset: ik}
  reference: {enabled: true}
