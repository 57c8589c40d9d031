# @package _global_
# "Fixed Offset w/o Reference" (§IV-B baseline): fixed nominal offset, no kinematic reference, "a
# purely learning-based controller". Off: the Table II rows that read the reference -- joint
# imitation (q_ref), foot height tracking (swing heights, stance schedule) and feet contact
# consistency (the reference's stance schedule s_f); lalo.env.rewards.REFERENCE_TERMS, checked by
# the env. The gait phase stays in the observation (Table I "Phase Input": same architecture) as a
# clock that no reward ties to. docs/ablation.md.
variant:
  name: fixed_offset_no_ref
  base_height_weight: 2.0   # Table II's value, not yet tuned (docs/ablation.md)
env:
  actions: {offset: fixed}
  reference: {enabled: false}
reward:
  terms:
    base_height_tracking: {weight: "${variant.base_height_weight}"}
    feet_contact_consistency: {enabled: false}
    joint_imitation: {enabled: false}
    foot_height_tracking: {enabled: false}
