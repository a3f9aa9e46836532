<?xml version="1.0"?>
<!--
  PUMA-560 links 2 and 3 as a planar two-link arm, the model of
  "A Reduced Order Observer for Underwater Manipulators Using Potentiometers for Position
  Measurements", section V.A.

  Conventions: q = 0 has both links horizontal along +x; the joint axes are -y, so a positive angle
  lifts the link against gravity (-z); the elbow angle is relative to the upper arm.

  Inertial values are derived from the paper's lumped parameters (SI units, g0 = 9.81 m/s^2):
    m2*c2 = g2/g0, l1 = h1/(m2*c2), m1*c1 = g1/g0 - m2*l1,
    I2 = h2 - m2*c2^2, I1 = h0 - h2 - m2*l1^2 - m1*c1^2   (I about the centre of mass, axis y).
  Free choices: the link masses m1 = 17.4 kg and m2 = 4.8 kg (published PUMA-560 link masses);
  everything else follows. l1 = 0.432011 m (PUMA-560: 0.4318 m).
  The rotor inertias im1 = 4.71, im2 = 0.83 kg m^2 have no URDF field: they are the
  `rotor_inertia` parameter, put into model.armature by manip_observer.
  Viscous friction f1 = 27.6, f2 = 4.54 N m s/rad is the joint damping (applied by manip_observer).
  Effort limits: peak joint torques quoted for PUMA-560 joints 2 and 3.
-->
<robot name="puma560_links23">
  <link name="base_link"/>

  <joint name="shoulder" type="revolute">
    <parent link="base_link"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="186.4" velocity="4.0"/>
    <dynamics damping="27.6" friction="0.0"/>
  </joint>

  <link name="upper_arm">
    <inertial>
      <origin xyz="0.09869991713389949 0 0" rpy="0 0 0"/>
      <mass value="17.4"/>
      <inertia ixx="0.05" ixy="0" ixz="0" iyy="0.680655611022885" iyz="0" izz="0.680655611022885"/>
    </inertial>
  </link>

  <joint name="elbow" type="revolute">
    <parent link="upper_arm"/>
    <child link="forearm"/>
    <origin xyz="0.43201062573789845 0 0" rpy="0 0 0"/>
    <axis xyz="0 -1 0"/>
    <limit lower="-3.14159" upper="3.14159" effort="89.4" velocity="4.0"/>
    <dynamics damping="4.54" friction="0.0"/>
  </joint>

  <link name="forearm">
    <inertial>
      <origin xyz="0.17987597689432552 0 0" rpy="0 0 0"/>
      <mass value="4.8"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.18069423809429794" iyz="0" izz="0.18069423809429794"/>
    </inertial>
  </link>
</robot>
