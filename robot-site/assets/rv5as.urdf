<?xml version="1.0"?>
<!--
  Mitsubishi Electric MELFA RV-5AS (ASSISTA) - kinematic description for Teleop.

  Written for this project from the published kinematic facts collected in
  shared/reference/melfa.md section 5.1 (which summarises the joint table of Mitsubishi's
  MEAP melfa_description rv5as URDF and its MoveIt configuration). Only kinematics and
  limits are described: no meshes, no inertias (the source has none either).

  Facts used:
    - zero pose: every link stacked along +z, the arm points straight up;
    - joint origins (parent frame, m): J1 (0,0,0), J2 (0,0,0.254), J3 (0,0,0.410),
      J4 (0,0,0), J5 (0,0,0.500), J6 (0,0,0.125); no rpy offsets;
    - axes: J1 z, J2 y, J3 y, J4 z, J5 y, J6 z;
    - position limits (rad): +-4.18879, +-2.58309, +-2.61799, +-3.49066, +-2.0944, +-3.49066;
    - velocity limits (rad/s): 2.16421, 2.16421, 2.16421, 3.4383, 6.21337, 6.28318;
    - acceleration limits (rad/s^2, MoveIt joint_limits, stored in the URDF 1.2
      "acceleration" attribute, hence version="1.2"): 6, 6, 6, 9, 18, 18;
    - effort is a placeholder (1), as in the source;
    - flange at zero pose: z = 0.254 + 0.410 + 0.500 + 0.125 = 1.289 m; default TCP = flange.
-->
<robot name="rv5as" version="1.2">
  <link name="base"/>
  <link name="shoulder"/>
  <link name="upper_arm"/>
  <link name="elbow"/>
  <link name="forearm"/>
  <link name="wrist"/>
  <link name="flange"/>

  <!-- J1: waist, vertical axis through the base origin. -->
  <joint name="joint_1" type="revolute">
    <parent link="base"/>
    <child link="shoulder"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.18879" upper="4.18879" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J2: shoulder pitch, 254 mm above the base. -->
  <joint name="joint_2" type="revolute">
    <parent link="shoulder"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.254" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.58309" upper="2.58309" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J3: elbow pitch, upper arm 410 mm. -->
  <joint name="joint_3" type="revolute">
    <parent link="upper_arm"/>
    <child link="elbow"/>
    <origin xyz="0 0 0.410" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.61799" upper="2.61799" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J4: forearm roll, coincident with J3 along the arm. -->
  <joint name="joint_4" type="revolute">
    <parent link="elbow"/>
    <child link="forearm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.49066" upper="3.49066" effort="1" velocity="3.4383" acceleration="9"/>
  </joint>

  <!-- J5: wrist pitch at the wrist centre, forearm 500 mm. -->
  <joint name="joint_5" type="revolute">
    <parent link="forearm"/>
    <child link="wrist"/>
    <origin xyz="0 0 0.500" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" effort="1" velocity="6.21337" acceleration="18"/>
  </joint>

  <!-- J6: flange roll, 125 mm from the wrist centre to the flange face. -->
  <joint name="joint_6" type="revolute">
    <parent link="wrist"/>
    <child link="flange"/>
    <origin xyz="0 0 0.125" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.49066" upper="3.49066" effort="1" velocity="6.28318" acceleration="18"/>
  </joint>
</robot>
