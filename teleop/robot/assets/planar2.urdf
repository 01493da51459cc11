<?xml version="1.0"?>
<!--
  planar2: a 2-DOF planar arm for the teleoperation testbed.

  Both joints rotate about the world z axis, so with gravity along -z gravity exerts no joint
  torque (g(q) = 0) and the dynamics are exactly the textbook two-link arm:
    link i: length 1.0 m, mass 1.0 kg, centre of mass 0.5 m along the link, izz 0.05 kg m^2
    M(q) = [[a + 2 b cos q2, d + b cos q2], [d + b cos q2, d]]
    a = m1 lc1^2 + I1 + m2 (l1^2 + lc2^2) + I2 = 1.6,  b = m2 l1 lc2 = 0.5,  d = m2 lc2^2 + I2 = 0.3
  The arm lies in the plane z = 0 of the base frame; the end effector "ee" is a massless fixed
  frame at the tip of link 2 (x = 1.0 m in link2's frame). Load with URDF_USE_INERTIA_FROM_FILE.
  Collision shapes are boxes along each link so that link 2 can push against a wall.
  Explicit zero inertials on base and ee: PyBullet gives a link without <inertial> mass 1 kg.
  iyy = izz = 0.05 (a rod along x): PyBullet silently zeroes an inertia that breaks the triangle
  inequality (ixx + iyy >= izz), so ixx = iyy = 0.01 with izz = 0.05 would load as izz = 0.
  Only izz enters the planar dynamics.
-->
<robot name="planar2">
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
    <axis xyz="0 0 1"/>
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
    <axis xyz="0 0 1"/>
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
