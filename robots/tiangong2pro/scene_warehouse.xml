<!-- Box-handling scene (paper §IV-D): floor, a 5 kg 0.30 x 0.40 x 0.30 m box, a rack and a pallet stack.
     Collision bits: 1 = floor/robot, 2 = box world (box, paddles, rack, pallet). -->
<mujoco model="tiangong2pro_warehouse">
  <include file="scene_flat.xml"/>
  <worldbody>
    <!-- the box to carry: 5 kg, I = m/12 (b^2 + c^2) ~ (0.104, 0.075, 0.104) -->
    <body name="box" pos="0.9 0 0.95">
      <freejoint name="box_root"/>
      <inertial pos="0 0 0" mass="5.0" diaginertia="0.104 0.075 0.104"/>
      <geom name="box" type="box" size="0.15 0.2 0.15" contype="3" conaffinity="3" condim="4" friction="1.0 0.005 0.0001" rgba="0.76 0.6 0.42 1"/>
      <site name="box_center" size="0.01"/>
    </body>
    <!-- rack: a shelf at 0.80 m -->
    <body name="rack" pos="0.9 0 0">
      <geom name="rack_shelf" type="box" size="0.3 0.35 0.02" pos="0 0 0.78" contype="2" conaffinity="2" rgba="0.4 0.4 0.45 1"/>
      <geom type="box" size="0.02 0.02 0.39" pos="0.28 0.33 0.39" contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>
      <geom type="box" size="0.02 0.02 0.39" pos="-0.28 0.33 0.39" contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>
      <geom type="box" size="0.02 0.02 0.39" pos="0.28 -0.33 0.39" contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>
      <geom type="box" size="0.02 0.02 0.39" pos="-0.28 -0.33 0.39" contype="0" conaffinity="0" rgba="0.4 0.4 0.45 1"/>
    </body>
    <!-- pallet stack: a 0.15 m pallet with two boxes on it (static) for depalletizing -->
    <body name="pallet" pos="-1.0 1.2 0">
      <geom name="pallet" type="box" size="0.4 0.6 0.075" pos="0 0 0.075" contype="2" conaffinity="2" rgba="0.55 0.4 0.25 1"/>
      <geom name="pallet_box_0" type="box" size="0.15 0.2 0.15" pos="0 -0.25 0.30" contype="2" conaffinity="2" rgba="0.76 0.6 0.42 1"/>
      <geom name="pallet_box_1" type="box" size="0.15 0.2 0.15" pos="0 0.25 0.30" contype="2" conaffinity="2" rgba="0.76 0.6 0.42 1"/>
    </body>
  </worldbody>
</mujoco>
