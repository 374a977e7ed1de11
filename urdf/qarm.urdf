<?xml version="1.0"?>
<!--
  Quanser QArm, 4 DOF + gripper, for the controller's nominal model (Pinocchio) and the simulated
  twin (MuJoCo); both load this file as it is. robot_state_publisher shows it in RViz.

  Kinematics: Quanser's published dimensions (QArm user manual, the DH parameters of its forward
  kinematics): base height L1 = 0.14 m, upper arm L2 = 0.35 m with an offset L3 = 0.05 m at the
  elbow, forearm L4 = 0.25 m to the wrist and L5 = 0.15 m from the wrist to the gripper.
  Joint names as Quanser's ROS 2 driver publishes them. Limits as published: base ±170°
  (±17π/18), shoulder ±85° (±17π/36), elbow −95°…+75° (−19π/36…15π/36), wrist ±160° (±8π/9).

  Pose at q = 0: the upper arm points up (+z), the forearm forward (+x), an "L" as at the arm's
  home position. Shoulder and elbow rotate about +y: a positive angle tilts the link ahead of it
  forward and down. The wrist rotates about the forearm's axis (+x). The gripper is fixed here
  (its joint is published by the driver but not controlled).

  Masses and inertias: Quanser does not publish them. ASSUMED: a moving mass of 2.0 kg in total
  (the arm's stated weight without its base is about 2 kg), split by the size of each link and
  where its motor sits: turret 0.5 kg (base-yaw motor housing and shoulder motor), upper arm
  0.6 kg (elbow motor at its top), forearm 0.5 kg (wrist motor), wrist and gripper 0.4 kg. Each
  inertia is that of a uniform box of the link's size about its centre of mass,
  I_xx = m (l_y² + l_z²) / 12 and so on; the boxes are the visual shapes below. Efforts and
  velocities are the Dynamixel-class actuators' order of magnitude (ASSUMED); the controller
  does not read them, the plant's torque per PWM (its own config) bounds the torque.
-->
<robot name="qarm">
  <mujoco>
    <!-- MuJoCo's URDF import: keep the joint frames as given, inertias as given. -->
    <compiler angle="radian" balanceinertia="false" discardvisual="true" fusestatic="true"/>
  </mujoco>

  <link name="base_link">
    <!-- The fixed base on the table; its mass does not enter the dynamics. -->
    <inertial>
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <mass value="1.5"/>
      <inertia ixx="0.0117" ixy="0" ixz="0" iyy="0.0117" iyz="0" izz="0.0225"/>
    </inertial>
    <visual>
      <origin xyz="0 0 -0.03" rpy="0 0 0"/>
      <geometry><box size="0.30 0.30 0.06"/></geometry>
    </visual>
  </link>

  <joint name="base_joint" type="revolute">
    <parent link="base_link"/>
    <child link="yaw_link"/>
    <origin xyz="0 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-2.9670597283903604" upper="2.9670597283903604" effort="10" velocity="6.0"/>
  </joint>

  <link name="yaw_link">
    <!-- Turret, 0.12 x 0.12 x 0.14 m, 0.5 kg (ASSUMED, see above). -->
    <inertial>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.0014166666666666668" ixy="0" ixz="0" iyy="0.0014166666666666668" iyz="0" izz="0.0012"/>
    </inertial>
    <visual>
      <origin xyz="0 0 0.07" rpy="0 0 0"/>
      <geometry><box size="0.12 0.12 0.14"/></geometry>
    </visual>
  </link>

  <joint name="shoulder_joint" type="revolute">
    <parent link="yaw_link"/>
    <child link="upper_arm_link"/>
    <origin xyz="0 0 0.14" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.4835298641951802" upper="1.4835298641951802" effort="10" velocity="6.0"/>
  </joint>

  <link name="upper_arm_link">
    <!-- Upper arm, 0.05 x 0.05 x 0.35 m, 0.6 kg (ASSUMED), centre halfway to the elbow. -->
    <inertial>
      <origin xyz="0.025 0 0.175" rpy="0 0 0"/>
      <mass value="0.6"/>
      <inertia ixx="0.00625" ixy="0" ixz="0" iyy="0.00625" iyz="0" izz="0.00025"/>
    </inertial>
    <visual>
      <origin xyz="0.025 0 0.175" rpy="0 0 0"/>
      <geometry><box size="0.05 0.05 0.35"/></geometry>
    </visual>
  </link>

  <joint name="arm_joint" type="revolute">
    <!-- The elbow: at the upper arm's top, offset L3 = 0.05 m forward. -->
    <parent link="upper_arm_link"/>
    <child link="forearm_link"/>
    <origin xyz="0.05 0 0.35" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="-1.6580627893946132" upper="1.3089969389957472" effort="10" velocity="6.0"/>
  </joint>

  <link name="forearm_link">
    <!-- Forearm, 0.25 x 0.045 x 0.045 m, 0.5 kg (ASSUMED). -->
    <inertial>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <mass value="0.5"/>
      <inertia ixx="0.00016875" ixy="0" ixz="0" iyy="0.0026885416666666667" iyz="0" izz="0.0026885416666666667"/>
    </inertial>
    <visual>
      <origin xyz="0.125 0 0" rpy="0 0 0"/>
      <geometry><box size="0.25 0.045 0.045"/></geometry>
    </visual>
  </link>

  <joint name="wrist_joint" type="revolute">
    <parent link="forearm_link"/>
    <child link="wrist_link"/>
    <origin xyz="0.25 0 0" rpy="0 0 0"/>
    <axis xyz="1 0 0"/>
    <limit lower="-2.792526803190927" upper="2.792526803190927" effort="5" velocity="6.0"/>
  </joint>

  <link name="wrist_link">
    <!-- Wrist and gripper, 0.15 x 0.06 x 0.06 m, 0.4 kg (ASSUMED). -->
    <inertial>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <mass value="0.4"/>
      <inertia ixx="0.00024" ixy="0" ixz="0" iyy="0.00087" iyz="0" izz="0.00087"/>
    </inertial>
    <visual>
      <origin xyz="0.075 0 0" rpy="0 0 0"/>
      <geometry><box size="0.15 0.06 0.06"/></geometry>
    </visual>
  </link>

  <joint name="gripper_joint" type="fixed">
    <!-- The gripper's frame at the end of L5; fixed in this model. -->
    <parent link="wrist_link"/>
    <child link="gripper_link"/>
    <origin xyz="0.15 0 0" rpy="0 0 0"/>
  </joint>

  <link name="gripper_link"/>
</robot>
