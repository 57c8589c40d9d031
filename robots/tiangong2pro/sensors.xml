<!-- Sensors shared by every scene (they reference the geom "floor"). -->
<mujoco>
  <sensor>
    <!-- pelvis IMU (Table I inputs) -->
    <gyro name="imu_gyro" site="imu"/>
    <accelerometer name="imu_acc" site="imu"/>
    <framequat name="imu_quat" objtype="site" objname="imu"/>
    <!-- privileged: true base velocity in the base (IMU) frame -->
    <velocimeter name="base_linvel" site="imu"/>
    <!-- per-foot net contact force with the floor (world frame) -->
    <contact name="left_foot_force" body1="left_foot_link" geom2="floor" data="force" reduce="netforce"/>
    <contact name="right_foot_force" body1="right_foot_link" geom2="floor" data="force" reduce="netforce"/>
    <!-- feet and hands -->
    <framepos name="left_foot_pos" objtype="site" objname="left_foot"/>
    <framepos name="right_foot_pos" objtype="site" objname="right_foot"/>
    <framelinvel name="left_foot_vel" objtype="site" objname="left_foot"/>
    <framelinvel name="right_foot_vel" objtype="site" objname="right_foot"/>
    <framepos name="left_hand_pos" objtype="site" objname="left_hand"/>
    <framepos name="right_hand_pos" objtype="site" objname="right_hand"/>
    <!-- undesired contacts (Table II collision row): every sensor named undesired_* is counted -->
    <contact name="undesired_pelvis" geom1="pelvis_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_torso" geom1="torso_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_left_thigh" geom1="left_thigh_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_right_thigh" geom1="right_thigh_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_left_knee" geom1="left_knee_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_right_knee" geom1="right_knee_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_left_shank" geom1="left_shank_col" geom2="floor" data="found" reduce="mindist"/>
    <contact name="undesired_right_shank" geom1="right_shank_col" geom2="floor" data="found" reduce="mindist"/>
  </sensor>
</mujoco>
