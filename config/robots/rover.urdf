<?xml version="1.0"?>
<!--
  slamcal's test rover: a differential-drive base with a pan-tilt head on a mast.

  Frames (REP-103: x forward, y left, z up):
    base_footprint  on the floor under the axle midpoint (the root)
    base_link       axle midpoint, 0.10 m up (the wheel radius)
    wheel_left_link, wheel_right_link   continuous joints about y, 0.22 m to each side
    caster_link     a fixed rear caster
    mast_link       top of the chassis, 0.10 m forward and 0.10 m above base_link
    pan_link        0.60 m up the mast, after `pan` (revolute about z)
    pan_tilt_head   0.03 m forward and 0.05 m above the pan axis, after `tilt` (revolute about y)

  So footprint_T_head(pan, tilt) = Trans(0.10, 0, 0.80) Rz(pan) Trans(0.03, 0, 0.05) Ry(tilt):
  the head origin is at (0.10 + 0.03 cos(pan), 0.03 sin(pan), 0.85) m.
  Written for slamcal (Apache-2.0); no meshes, simple boxes and cylinders.
-->
<robot name="slamcal_rover">
  <link name="base_footprint"/>

  <joint name="base_footprint_joint" type="fixed">
    <parent link="base_footprint"/>
    <child link="base_link"/>
    <origin xyz="0 0 0.10" rpy="0 0 0"/>
  </joint>

  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <mass value="12.0"/>
      <inertia ixx="0.2" ixy="0" ixz="0" iyy="0.3" iyz="0" izz="0.4"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><box size="0.50 0.36 0.10"/></geometry>
    </visual>
    <collision>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><box size="0.50 0.36 0.10"/></geometry>
    </collision>
  </link>

  <joint name="wheel_left_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_left_link"/>
    <origin xyz="0 0.22 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" velocity="10"/>
  </joint>

  <link name="wheel_left_link">
    <inertial>
      <mass value="1.0"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.003"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.10" length="0.04"/></geometry>
    </visual>
  </link>

  <joint name="wheel_right_joint" type="continuous">
    <parent link="base_link"/>
    <child link="wheel_right_link"/>
    <origin xyz="0 -0.22 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit effort="20" velocity="10"/>
  </joint>

  <link name="wheel_right_link">
    <inertial>
      <mass value="1.0"/>
      <inertia ixx="0.003" ixy="0" ixz="0" iyy="0.005" iyz="0" izz="0.003"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="1.5707963267948966 0 0"/>
      <geometry><cylinder radius="0.10" length="0.04"/></geometry>
    </visual>
  </link>

  <joint name="caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="caster_link"/>
    <origin xyz="-0.20 0 -0.05" rpy="0 0 0"/>
  </joint>

  <link name="caster_link">
    <visual>
      <geometry><sphere radius="0.05"/></geometry>
    </visual>
  </link>

  <joint name="mast_joint" type="fixed">
    <parent link="base_link"/>
    <child link="mast_link"/>
    <origin xyz="0.10 0 0.10" rpy="0 0 0"/>
  </joint>

  <link name="mast_link">
    <inertial>
      <origin xyz="0 0 0.30" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.045" ixy="0" ixz="0" iyy="0.045" iyz="0" izz="0.001"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.30" rpy="0 0 0"/>
      <geometry><cylinder radius="0.02" length="0.60"/></geometry>
    </visual>
  </link>

  <joint name="pan" type="revolute">
    <parent link="mast_link"/>
    <child link="pan_link"/>
    <origin xyz="0 0 0.60" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.6" upper="2.6" effort="5" velocity="4"/>
  </joint>

  <link name="pan_link">
    <inertial>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0002" ixy="0" ixz="0" iyy="0.0002" iyz="0" izz="0.0002"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.025" rpy="0 0 0"/>
      <geometry><box size="0.06 0.08 0.05"/></geometry>
    </visual>
  </link>

  <joint name="tilt" type="revolute">
    <parent link="pan_link"/>
    <child link="pan_tilt_head"/>
    <origin xyz="0.03 0 0.05" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.8" upper="0.8" effort="5" velocity="4"/>
  </joint>

  <link name="pan_tilt_head">
    <inertial>
      <origin xyz="0.03 0 0.03" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0005"/>
    </inertial>
    <visual>
      <origin xyz="0.03 0 0.03" rpy="0 0 0"/>
      <geometry><box size="0.10 0.16 0.08"/></geometry>
    </visual>
  </link>
</robot>
