<!-- Training / evaluation scene: the robot on a flat floor. -->
<mujoco model="tiangong2pro_flat">
  <include file="robot.xml"/>
  <option timestep="0.002" integrator="implicitfast" cone="pyramidal" iterations="10" ls_iterations="20">
    <flag eulerdamp="disable"/>
  </option>
  <size memory="8M"/>
  <visual><global offwidth="1280" offheight="960"/><headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.3 0.4 0.5" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.05" material="grid" contype="1" conaffinity="1" condim="3"/>
    <camera name="side" pos="3.2 -3.2 1.1" xyaxes="0.707 0.707 0 -0.08 0.08 0.99" mode="trackcom"/>
  </worldbody>
  <include file="sensors.xml"/>
</mujoco>
