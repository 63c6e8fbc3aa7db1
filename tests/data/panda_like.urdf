<?xml version="1.0"?>
<!-- A 7-DoF arm shaped like a Franka Emika Panda, written for armscale's tests (not Franka's file):
     joint frames from the Panda's published Craig-convention DH table (d1 = 0.333, d3 = 0.316,
     a4 = 0.0825, a5 = -0.0825, d5 = 0.384, a7 = 0.088, flange 0.107 m), its published joint and
     torque limits, link masses rounded from published identification figures (about 16 kg of links
     and a 0.73 kg hand), and CoMs and inertias of our own rough choosing. Viscous damping stands in
     for joint friction. -->
<robot name="panda_like">
  <link name="panda_link0"/>
  <link name="panda_link1"><inertial><origin xyz="0 -0.03 -0.07"/><mass value="4.97"/>
    <inertia ixx="0.035" iyy="0.032" izz="0.010" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link2"><inertial><origin xyz="0 -0.07 0.03"/><mass value="0.65"/>
    <inertia ixx="0.008" iyy="0.003" izz="0.009" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link3"><inertial><origin xyz="0.04 0.03 -0.07"/><mass value="3.23"/>
    <inertia ixx="0.037" iyy="0.036" izz="0.011" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link4"><inertial><origin xyz="-0.05 0.10 0.03"/><mass value="3.59"/>
    <inertia ixx="0.026" iyy="0.020" izz="0.028" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link5"><inertial><origin xyz="0 0.04 -0.11"/><mass value="1.23"/>
    <inertia ixx="0.036" iyy="0.029" izz="0.009" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link6"><inertial><origin xyz="0.06 -0.01 -0.01"/><mass value="1.67"/>
    <inertia ixx="0.002" iyy="0.004" izz="0.005" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_link7"><inertial><origin xyz="0.01 0 0.06"/><mass value="0.74"/>
    <inertia ixx="0.013" iyy="0.010" izz="0.005" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_hand"><inertial><origin xyz="0 0 0.04"/><mass value="0.73"/>
    <inertia ixx="0.003" iyy="0.0005" izz="0.003" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="panda_tcp"/>
  <joint name="panda_joint1" type="revolute"><parent link="panda_link0"/><child link="panda_link1"/>
    <origin xyz="0 0 0.333"/><axis xyz="0 0 1"/><dynamics damping="1.0"/>
    <limit effort="87" velocity="2.175" lower="-2.8973" upper="2.8973"/></joint>
  <joint name="panda_joint2" type="revolute"><parent link="panda_link1"/><child link="panda_link2"/>
    <origin rpy="-1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="1.0"/>
    <limit effort="87" velocity="2.175" lower="-1.7628" upper="1.7628"/></joint>
  <joint name="panda_joint3" type="revolute"><parent link="panda_link2"/><child link="panda_link3"/>
    <origin xyz="0 -0.316 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="1.0"/>
    <limit effort="87" velocity="2.175" lower="-2.8973" upper="2.8973"/></joint>
  <joint name="panda_joint4" type="revolute"><parent link="panda_link3"/><child link="panda_link4"/>
    <origin xyz="0.0825 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="1.0"/>
    <limit effort="87" velocity="2.175" lower="-3.0718" upper="-0.0698"/></joint>
  <joint name="panda_joint5" type="revolute"><parent link="panda_link4"/><child link="panda_link5"/>
    <origin xyz="-0.0825 0.384 0" rpy="-1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="0.3"/>
    <limit effort="12" velocity="2.61" lower="-2.8973" upper="2.8973"/></joint>
  <joint name="panda_joint6" type="revolute"><parent link="panda_link5"/><child link="panda_link6"/>
    <origin rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="0.3"/>
    <limit effort="12" velocity="2.61" lower="-0.0175" upper="3.7525"/></joint>
  <joint name="panda_joint7" type="revolute"><parent link="panda_link6"/><child link="panda_link7"/>
    <origin xyz="0.088 0 0" rpy="1.5707963267948966 0 0"/><axis xyz="0 0 1"/><dynamics damping="0.3"/>
    <limit effort="12" velocity="2.61" lower="-2.8973" upper="2.8973"/></joint>
  <joint name="panda_hand_joint" type="fixed"><parent link="panda_link7"/><child link="panda_hand"/>
    <origin xyz="0 0 0.107" rpy="0 0 -0.7853981633974483"/></joint>
  <joint name="panda_tcp_joint" type="fixed"><parent link="panda_hand"/><child link="panda_tcp"/>
    <origin xyz="0 0 0.1034"/></joint>
</robot>
