<?xml version="1.0"?>
<!--
  Mitsubishi Electric MELFA RV-5AS (ASSISTA) - kinematic description for Teleop.

  Written for this project from the published kinematic facts collected in
  docs/reference/melfa.md section 5.1 (which summarises the joint table of Mitsubishi's
  MEAP melfa_description rv5as URDF and its MoveIt configuration). Kinematics and limits are
  the published facts; the geometry is ours: no meshes, no inertias.

  Joint names are j1..j6, the names of JointState (docs/CONTRACT.md section 5), so any viewer (Unity's
  URDF importer, Foxglove's 3D panel, a browser) poses the model from /joint_states or /tf.

  Visual and collision geometry: primitives (cylinders and boxes) of our own, sized from the
  link lengths below with radii that are APPROXIMATIONS chosen to look like the arm (the real
  castings are shaped, not cylinders); coloured like the arm: white links, dark grey base and
  joint housings. Collision = visual, good enough for coarse checks, not for planning margins.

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
  <material name="melfa_white"><color rgba="0.93 0.93 0.91 1"/></material>
  <material name="melfa_grey"><color rgba="0.30 0.31 0.33 1"/></material>
  <link name="base">
    <visual><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><cylinder radius="0.11" length="0.1"/></geometry><material name="melfa_grey"/></visual>
    <collision><origin xyz="0 0 0.05" rpy="0 0 0"/><geometry><cylinder radius="0.11" length="0.1"/></geometry></collision>
  </link>
  <link name="shoulder">
    <visual><origin xyz="0 0 0.175" rpy="0 0 0"/><geometry><cylinder radius="0.085" length="0.16"/></geometry><material name="melfa_white"/></visual>
    <collision><origin xyz="0 0 0.175" rpy="0 0 0"/><geometry><cylinder radius="0.085" length="0.16"/></geometry></collision>
  </link>
  <link name="upper_arm">
    <visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.08" length="0.17"/></geometry><material name="melfa_grey"/></visual>
    <collision><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.08" length="0.17"/></geometry></collision>
    <visual><origin xyz="0 0 0.205" rpy="0 0 0"/><geometry><box size="0.1 0.09 0.33"/></geometry><material name="melfa_white"/></visual>
    <collision><origin xyz="0 0 0.205" rpy="0 0 0"/><geometry><box size="0.1 0.09 0.33"/></geometry></collision>
  </link>
  <link name="elbow">
    <visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.065" length="0.14"/></geometry><material name="melfa_grey"/></visual>
    <collision><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.065" length="0.14"/></geometry></collision>
  </link>
  <link name="forearm">
    <visual><origin xyz="0 0 0.25" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.4"/></geometry><material name="melfa_white"/></visual>
    <collision><origin xyz="0 0 0.25" rpy="0 0 0"/><geometry><cylinder radius="0.05" length="0.4"/></geometry></collision>
  </link>
  <link name="wrist">
    <visual><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.048" length="0.11"/></geometry><material name="melfa_grey"/></visual>
    <collision><origin xyz="0 0 0" rpy="1.5708 0 0"/><geometry><cylinder radius="0.048" length="0.11"/></geometry></collision>
    <visual><origin xyz="0 0 0.075" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.07"/></geometry><material name="melfa_white"/></visual>
    <collision><origin xyz="0 0 0.075" rpy="0 0 0"/><geometry><cylinder radius="0.04" length="0.07"/></geometry></collision>
  </link>
  <link name="flange">
    <visual><origin xyz="0 0 -0.006" rpy="0 0 0"/><geometry><cylinder radius="0.032" length="0.012"/></geometry><material name="melfa_grey"/></visual>
    <collision><origin xyz="0 0 -0.006" rpy="0 0 0"/><geometry><cylinder radius="0.032" length="0.012"/></geometry></collision>
  </link>

  <!-- J1: waist, vertical axis through the base origin. -->
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="shoulder"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-4.18879" upper="4.18879" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J2: shoulder pitch, 254 mm above the base. -->
  <joint name="j2" type="revolute">
    <parent link="shoulder"/>
    <child link="upper_arm"/>
    <origin xyz="0 0 0.254" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.58309" upper="2.58309" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J3: elbow pitch, upper arm 410 mm. -->
  <joint name="j3" type="revolute">
    <parent link="upper_arm"/>
    <child link="elbow"/>
    <origin xyz="0 0 0.410" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.61799" upper="2.61799" effort="1" velocity="2.16421" acceleration="6"/>
  </joint>

  <!-- J4: forearm roll, coincident with J3 along the arm. -->
  <joint name="j4" type="revolute">
    <parent link="elbow"/>
    <child link="forearm"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.49066" upper="3.49066" effort="1" velocity="3.4383" acceleration="9"/>
  </joint>

  <!-- J5: wrist pitch at the wrist centre, forearm 500 mm. -->
  <joint name="j5" type="revolute">
    <parent link="forearm"/>
    <child link="wrist"/>
    <origin xyz="0 0 0.500" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-2.0944" upper="2.0944" effort="1" velocity="6.21337" acceleration="18"/>
  </joint>

  <!-- J6: flange roll, 125 mm from the wrist centre to the flange face. -->
  <joint name="j6" type="revolute">
    <parent link="wrist"/>
    <child link="flange"/>
    <origin xyz="0 0 0.125" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3.49066" upper="3.49066" effort="1" velocity="6.28318" acceleration="18"/>
  </joint>
</robot>
