<?xml version="1.0"?>
<!--
  dancer: a 1.6 m wheeled dance-partner robot. A mobile base (the planar root joint x, y, theta is
  added in code) carries, at the waist 0.75 m above the floor, a torso on three spring-damped
  revolute joints: roll (about x), pitch (about y), twist (about z), in that order, all through the
  same point (a gimbal). The springs and dampers are in models/dancer.yaml (URDF cannot carry
  them); the reasoning behind every number below is written there too.
  Frames: body x forward, y left, z up. `imu` is the IMU on the torso disk, `handle` is where the
  person holds (on the torso axis, so a horizontal push pitches/rolls and a torque twists).
-->
<robot name="dancer">
  <!-- Lower body: chassis, three omni wheels and motors, batteries. Origin on the floor. -->
  <link name="base_link">
    <inertial>
      <origin xyz="0 0 0.20" rpy="0 0 0"/>
      <mass value="35.0"/>
      <inertia ixx="2.02" ixy="0" ixz="0" iyy="2.02" iyz="0" izz="1.18"/>
    </inertial>
    <!-- Visual only (the dynamics use the inertial values): skirt and wheel ring. -->
    <visual>
      <origin xyz="0 0 0.40" rpy="0 0 0"/>
      <geometry><cylinder radius="0.22" length="0.70"/></geometry>
    </visual>
    <visual>
      <origin xyz="0 0 0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.26" length="0.10"/></geometry>
    </visual>
  </link>

  <!-- Waist gimbal: roll ring, then pitch ring (light aluminium rings, CoM on the joint). -->
  <joint name="waist_roll" type="revolute">
    <parent link="base_link"/>
    <child link="waist_roll_link"/>
    <origin xyz="0 0 0.75" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-0.35" upper="0.35" effort="400" velocity="10"/>
  </joint>
  <link name="waist_roll_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.008"/>
    </inertial>
  </link>

  <joint name="waist_pitch" type="revolute">
    <parent link="waist_roll_link"/>
    <child link="waist_pitch_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-0.35" upper="0.35" effort="400" velocity="10"/>
  </joint>
  <link name="waist_pitch_link">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.004" iyz="0" izz="0.008"/>
    </inertial>
  </link>

  <!-- Upper body: chest, shoulders, arms in dance hold and head, as one rigid body. -->
  <joint name="waist_twist" type="revolute">
    <parent link="waist_pitch_link"/>
    <child link="torso"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.6" upper="0.6" effort="100" velocity="10"/>
  </joint>
  <link name="torso">
    <inertial>
      <origin xyz="0 0 0.3646" rpy="0 0 0"/>
      <mass value="19.2"/>
      <inertia ixx="0.64" ixy="0" ixz="0" iyy="0.64" iyz="0" izz="0.60"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.30" rpy="0 0 0"/>
      <geometry><cylinder radius="0.20" length="0.55"/></geometry>
    </visual>
    <visual>
      <origin xyz="0 0 0.74" rpy="0 0 0"/>
      <geometry><sphere radius="0.11"/></geometry>
    </visual>
  </link>

  <!-- IMU on the torso disk, axes aligned with the torso. -->
  <joint name="imu_mount" type="fixed">
    <parent link="torso"/>
    <child link="imu"/>
    <origin xyz="0 0 0.30" rpy="0 0 0"/>
  </joint>
  <link name="imu"/>

  <!-- Where the person holds: on the torso axis at 1.20 m above the floor. -->
  <joint name="handle_mount" type="fixed">
    <parent link="torso"/>
    <child link="handle"/>
    <origin xyz="0 0 0.45" rpy="0 0 0"/>
  </joint>
  <link name="handle"/>
</robot>
