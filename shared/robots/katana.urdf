<?xml version="1.0"?>
<!-- armscale model of the Neuronics Katana 300 6M180. Kinematics and inertial figures follow the
     katana_description package (katana_300_6m180); meshes and the Gazebo transmissions are left out.
     The effort limits below are that package's placeholders: justina/katana profiles override them
     with limits the motors can really deliver (gravity alone needs about 7 N·m at joint 2).
     The two finger joints are kept so that the loader's joint locking is exercised. -->
<robot name="katana_300_6m180">
  <link name="katana_base_link">
    <inertial><origin xyz="-0.000327 0.000908 0.058457"/><mass value="1.4047990875"/>
      <inertia ixx="0.003000703" ixy="0.000000864" ixz="-0.000011312" iyy="0.002974822" iyz="0.000036294" izz="0.001434739"/></inertial>
  </link>
  <link name="katana_base_frame"/>
  <joint name="katana_base_frame_joint" type="fixed">
    <parent link="katana_base_link"/><child link="katana_base_frame"/>
    <origin xyz="0 0 0.2015" rpy="0 0 0"/>
  </joint>

  <link name="katana_motor1_pan_link">
    <inertial><origin xyz="-0.000410 -0.001285 -0.016774"/><mass value="0.74793301875"/>
      <inertia ixx="0.001737241" ixy="0.000000421" ixz="0.000000650" iyy="0.000998782" iyz="0.000016114" izz="0.001349170"/></inertial>
  </link>
  <joint name="katana_motor1_pan_joint" type="revolute">
    <parent link="katana_base_link"/><child link="katana_motor1_pan_link"/>
    <origin xyz="0 0 0.2015" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit effort="1.5" lower="-3.025528" upper="2.891097" velocity="2.208932"/>
  </joint>

  <link name="katana_motor2_lift_link">
    <inertial><origin xyz="0.092420 0.005283 0.000172"/><mass value="0.80174941875"/>
      <inertia ixx="0.000478252" ixy="0.000081166" ixz="0.000003961" iyy="0.004314636" iyz="0.000000332" izz="0.004625444"/></inertial>
  </link>
  <joint name="katana_motor2_lift_joint" type="revolute">
    <parent link="katana_motor1_pan_link"/><child link="katana_motor2_lift_link"/>
    <origin xyz="0 0 0" rpy="1.57079632679 0 0"/><axis xyz="0 0 1"/>
    <limit effort="0.6" lower="-0.135228" upper="2.168572" velocity="1.190799"/>
  </joint>

  <link name="katana_motor3_lift_link">
    <inertial><origin xyz="0.058036 0.008963 -0.000187"/><mass value="0.79241664375"/>
      <inertia ixx="0.001156089" ixy="0.000112877" ixz="-0.000004398" iyy="0.002305646" iyz="-0.000000036" izz="0.003128648"/></inertial>
  </link>
  <joint name="katana_motor3_lift_joint" type="revolute">
    <parent link="katana_motor2_lift_link"/><child link="katana_motor3_lift_link"/>
    <origin xyz="0.19 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit effort="0.25" lower="-2.221804" upper="2.054223" velocity="1.190799"/>
  </joint>

  <link name="katana_motor4_lift_link">
    <inertial><origin xyz="0.050401 0.005807 0"/><mass value="0.69149323125"/>
      <inertia ixx="0.000765999" ixy="0.000045260" ixz="-0.000001210" iyy="0.001504115" iyz="0.000000147" izz="0.001887277"/></inertial>
  </link>
  <joint name="katana_motor4_lift_joint" type="revolute">
    <parent link="katana_motor3_lift_link"/><child link="katana_motor4_lift_link"/>
    <origin xyz="0.139 0 0" rpy="3.14159265359 0 0"/><axis xyz="0 0 1"/>
    <limit effort="0.1" lower="-2.033309" upper="1.876133" velocity="2.208932"/>
  </joint>

  <link name="katana_motor5_wrist_roll_link">
    <inertial><origin xyz="-0.003140899 0.000013920 0.001680144"/><mass value="0.25622555625"/>
      <inertia ixx="0.000120481" ixy="0.000000015" ixz="-0.000001089" iyy="0.000132130" iyz="-0.000000124" izz="0.000093522"/></inertial>
  </link>
  <joint name="katana_motor5_wrist_roll_joint" type="revolute">
    <parent link="katana_motor4_lift_link"/><child link="katana_motor5_wrist_roll_link"/>
    <origin xyz="0.1523 0 0" rpy="1.57079632679 0 -1.57079632679"/><axis xyz="0 0 1"/>
    <limit effort="0.01" lower="-2.993240" upper="2.870985" velocity="2.208932"/>
  </joint>

  <link name="katana_gripper_link">
    <inertial><origin xyz="-0.014379 0 0.000006"/><mass value="0.0552136183596"/>
      <inertia ixx="0.000011468" ixy="0" ixz="0.000000007" iyy="0.000013830" iyz="0" izz="0.000011290"/></inertial>
  </link>
  <joint name="katana_gripper_joint" type="fixed">
    <parent link="katana_motor5_wrist_roll_link"/><child link="katana_gripper_link"/>
    <origin xyz="0 0 -0.0323" rpy="0 1.57079632679 0"/>
  </joint>

  <link name="katana_r_finger_link">
    <inertial><origin xyz="0.001784 0.025167 -0.001603"/><mass value="0.0251722230462"/>
      <inertia ixx="0.000005990" ixy="0.000008473" ixz="0.000001448" iyy="0.000019757" iyz="-0.000000996" izz="0.000023588"/></inertial>
  </link>
  <joint name="katana_r_finger_joint" type="revolute">
    <parent link="katana_gripper_link"/><child link="katana_r_finger_link"/>
    <origin xyz="0.034 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit effort="0.5" lower="-0.44" upper="0.30" velocity="0.718834"/>
  </joint>
  <link name="katana_l_finger_link">
    <inertial><origin xyz="0.001784 0.025167 -0.001603"/><mass value="0.0251722230462"/>
      <inertia ixx="0.000005990" ixy="0.000008473" ixz="0.000001448" iyy="0.000019757" iyz="-0.000000996" izz="0.000023588"/></inertial>
  </link>
  <joint name="katana_l_finger_joint" type="revolute">
    <parent link="katana_gripper_link"/><child link="katana_l_finger_link"/>
    <origin xyz="0.034 0 0" rpy="3.14159265359 0 0"/><axis xyz="0 0 1"/>
    <limit effort="0.5" lower="-0.44" upper="0.30" velocity="0.718834"/>
  </joint>

  <!-- Tool frame at the finger tips (the KNI kinematics' tool point); no body attached. -->
  <link name="katana_gripper_tool_frame"/>
  <joint name="katana_gripper_tool_frame_joint" type="fixed">
    <parent link="katana_motor5_wrist_roll_link"/><child link="katana_gripper_tool_frame"/>
    <origin xyz="0 0 -0.1505" rpy="0 1.57079632679 0"/>
  </joint>
</robot>
