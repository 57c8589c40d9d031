<!-- The flat scene with a pelvis harness, for lalo.eval.reward_landscape: a mocap body "harness"
     and a soft weld that holds the pelvis frame at it (disabled per world through eq_active). It stands in
     for the balance a trained policy supplies, so a scripted gait can be scored by the reward table. -->
<mujoco model="tiangong2pro_harness">
  <include file="scene_flat.xml"/>
  <worldbody>
    <body name="harness" mocap="true" pos="0 0 0.891"/>
  </worldbody>
  <equality>
    <weld name="harness" body1="harness" body2="pelvis" relpose="0 0 0 1 0 0 0" solref="0.02 1"/>
  </equality>
</mujoco>
