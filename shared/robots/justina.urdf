<?xml version="1.0"?>
<!-- armscale model of Justina's left arm (Biorobotics Lab, UNAM).
     Kinematics, masses, inertias and damping follow the figures published with
     "Mass Estimation in Manipulation Tasks of Domestic Service Robots" (Negrete et al.).
     Effort limits are the Dynamixel current-mode ranges the authors simulated.
     Gravity is along +x of shoulders_left_link (the arm hangs along +x at q = 0). -->
<robot name="justina_left_arm">
  <link name="shoulders_left_link">
    <inertial><origin xyz="0.035 0.085 0"/><mass value="0.1"/><inertia ixx="0.1" iyy="0.1" izz="0.1" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link1">
    <inertial><origin xyz="0.0403 -0.015 0"/><mass value="0.35"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link2">
    <inertial><origin xyz="0.105 0 0"/><mass value="0.2"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link3">
    <inertial><origin xyz="0.21 0 0"/><mass value="0.18"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link4">
    <inertial><origin xyz="0.09 0 0"/><mass value="0.18"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link5">
    <inertial><origin xyz="0.18 0 0"/><mass value="0.18"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link6">
    <inertial><origin xyz="0.05 0 0"/><mass value="0.15"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <link name="left_arm_link7">
    <inertial><origin xyz="0.1 0 0"/><mass value="0.15"/><inertia ixx="0.3" iyy="0.3" izz="0.3" ixy="0" ixz="0" iyz="0"/></inertial>
  </link>
  <joint name="la_1_joint" type="revolute">
    <parent link="shoulders_left_link"/><child link="left_arm_link1"/>
    <origin xyz="0.055 0.09 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <dynamics damping="1.5"/>
    <limit effort="7.37" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_2_joint" type="revolute">
    <parent link="left_arm_link1"/><child link="left_arm_link2"/>
    <origin xyz="0.0603 0 0" rpy="0 0 0"/><axis xyz="0 0 -1"/>
    <dynamics damping="1.5"/>
    <limit effort="7.37" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_3_joint" type="revolute">
    <parent link="left_arm_link2"/><child link="left_arm_link3"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <dynamics damping="1.5"/>
    <limit effort="6.46" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_4_joint" type="revolute">
    <parent link="left_arm_link3"/><child link="left_arm_link4"/>
    <origin xyz="0.27 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <dynamics damping="1.5"/>
    <limit effort="7.37" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_5_joint" type="revolute">
    <parent link="left_arm_link4"/><child link="left_arm_link5"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <dynamics damping="1.5"/>
    <limit effort="6.46" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_6_joint" type="revolute">
    <parent link="left_arm_link5"/><child link="left_arm_link6"/>
    <origin xyz="0.2126 0 0" rpy="0 0 0"/><axis xyz="0 -1 0"/>
    <dynamics damping="1.5"/>
    <limit effort="6.46" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <joint name="la_7_joint" type="revolute">
    <parent link="left_arm_link6"/><child link="left_arm_link7"/>
    <origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <dynamics damping="1.5"/>
    <limit effort="6.46" velocity="10" lower="-3.0" upper="3.0"/>
  </joint>
  <!-- Palm of the gripper, 0.13 m past the wrist (joints 6 and 7 share an origin). The fingers reach
       0.13 m further; the authors' object sat between them, 0.205 m from joint 6 (see justina.toml). -->
  <link name="left_arm_grip_center"/>
  <joint name="la_grip_center_joint" type="fixed">
    <parent link="left_arm_link7"/><child link="left_arm_grip_center"/>
    <origin xyz="0.13 0 0" rpy="0 0 0"/>
  </joint>
</robot>
