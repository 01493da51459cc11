<?xml version="1.0"?>
<!--
  planar2_vertical (experiments only): the shipped planar2 arm turned into the vertical plane x-z.
  Identical links, masses and inertias (iyy = izz = 0.05, so M(q) is the same as planar2's), but
  both joints rotate about -y, so gravity (along -z) loads the joints: g(q) is up to about 19.6 N m
  at joint 1 with the arm horizontal (q = 0). Used to make the gravity-compensation error
  robot.gravity_error of a scenario matter (on planar2, g(q) = 0 and the error is a no-op).
-->
<robot name="planar2_vertical">
  <material name="grey"><color rgba="0.6 0.6 0.6 1.0"/></material>
  <material name="blue"><color rgba="0.2 0.4 0.8 1.0"/></material>
  <material name="orange"><color rgba="0.9 0.5 0.1 1.0"/></material>
  <material name="red"><color rgba="0.8 0.1 0.1 1.0"/></material>

  <link name="base">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.0"/>
      <inertia ixx="0.0" ixy="0.0" ixz="0.0" iyy="0.0" iyz="0.0" izz="0.0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.05" rpy="0 0 0"/>
      <geometry><cylinder radius="0.08" length="0.1"/></geometry>
      <material name="grey"/>
    </visual>
  </link>

  <joint name="joint1" type="revolute">
    <parent link="base"/>
    <child link="link1"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.0" upper="3.0" velocity="5.0" effort="50.0"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="link1">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.01" ixy="0.0" ixz="0.0" iyy="0.05" iyz="0.0" izz="0.05"/>
    </inertial>
    <visual>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <geometry><box size="1.0 0.06 0.06"/></geometry>
      <material name="blue"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.05" length="0.08"/></geometry>
      <material name="grey"/>
    </visual>
    <collision>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <geometry><box size="0.9 0.06 0.06"/></geometry>
    </collision>
  </link>

  <joint name="joint2" type="revolute">
    <parent link="link1"/>
    <child link="link2"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.0" upper="3.0" velocity="5.0" effort="50.0"/>
    <dynamics damping="0.0" friction="0.0"/>
  </joint>

  <link name="link2">
    <inertial>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <mass value="1.0"/>
      <inertia ixx="0.01" ixy="0.0" ixz="0.0" iyy="0.05" iyz="0.0" izz="0.05"/>
    </inertial>
    <visual>
      <origin xyz="0.5 0 0" rpy="0 0 0"/>
      <geometry><box size="1.0 0.05 0.05"/></geometry>
      <material name="orange"/>
    </visual>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><cylinder radius="0.045" length="0.07"/></geometry>
      <material name="grey"/>
    </visual>
    <!-- Link 2 collides along its whole length (tip included) so it can touch a wall. -->
    <collision>
      <origin xyz="0.525 0 0" rpy="0 0 0"/>
      <geometry><box size="0.95 0.05 0.05"/></geometry>
    </collision>
  </link>

  <joint name="ee_joint" type="fixed">
    <parent link="link2"/>
    <child link="ee"/>
    <origin xyz="1.0 0 0" rpy="0 0 0"/>
  </joint>

  <link name="ee">
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="0.0"/>
      <inertia ixx="0.0" ixy="0.0" ixz="0.0" iyy="0.0" iyz="0.0" izz="0.0"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><sphere radius="0.03"/></geometry>
      <material name="red"/>
    </visual>
  </link>
</robot>
