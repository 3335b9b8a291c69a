<?xml version="1.0"?>
<!-- A small spatial arm: three revolute joints with tilted axes, rotated and offset frames, full
     inertia tensors at offset, rotated inertial frames, a fixed flange in the chain and a
     prismatic finger off the chain (held at zero). -->
<robot name="spatial3">
  <link name="world"/>
  <joint name="mount" type="fixed">
    <parent link="world"/>
    <child link="base"/>
    <origin xyz="0.05 -0.02 0.1" rpy="0.1 0 0.2"/>
  </joint>
  <link name="base">
    <inertial>
      <origin xyz="0 0 0.05"/>
      <mass value="3.0"/>
      <inertia ixx="0.02" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/>
    </inertial>
  </link>
  <joint name="j1" type="revolute">
    <parent link="base"/>
    <child link="l1"/>
    <origin xyz="0 0 0.15" rpy="0 0 0.3"/>
    <axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/>
  </joint>
  <link name="l1">
    <inertial>
      <origin xyz="0.01 0.02 0.12" rpy="0.2 -0.1 0.3"/>
      <mass value="2.5"/>
      <inertia ixx="0.031" ixy="0.002" ixz="-0.001" iyy="0.028" iyz="0.003" izz="0.012"/>
    </inertial>
  </link>
  <joint name="j2" type="revolute">
    <parent link="l1"/>
    <child link="l2"/>
    <origin xyz="0.02 0 0.25" rpy="-1.5707963267948966 0 0.1"/>
    <axis xyz="0.1 0.0 0.9949874371066199"/>
    <limit lower="-3" upper="3" effort="50" velocity="3"/>
  </joint>
  <link name="l2">
    <inertial>
      <origin xyz="0.15 0.01 -0.02" rpy="0 0.3 0"/>
      <mass value="1.8"/>
      <inertia ixx="0.004" ixy="0.0005" ixz="0.0002" iyy="0.021" iyz="-0.0004" izz="0.02"/>
    </inertial>
  </link>
  <joint name="flange" type="fixed">
    <parent link="l2"/>
    <child link="l2_flange"/>
    <origin xyz="0.3 0 0" rpy="0 0.2 0"/>
  </joint>
  <link name="l2_flange">
    <inertial>
      <origin xyz="0.01 0 0"/>
      <mass value="0.3"/>
      <inertia ixx="0.0004" ixy="0" ixz="0" iyy="0.0003" iyz="0" izz="0.0003"/>
    </inertial>
  </link>
  <joint name="j3" type="continuous">
    <parent link="l2_flange"/>
    <child link="l3"/>
    <origin xyz="0.02 0.01 0" rpy="1.5707963267948966 0.1 0"/>
    <axis xyz="0 1 1"/>
  </joint>
  <link name="l3">
    <inertial>
      <origin xyz="0 0.05 0.1" rpy="0.1 0.2 0.3"/>
      <mass value="0.9"/>
      <inertia ixx="0.003" ixy="-0.0002" ixz="0.0001" iyy="0.0025" iyz="0.0003" izz="0.0012"/>
    </inertial>
  </link>
  <joint name="finger" type="prismatic">
    <parent link="l3"/>
    <child link="finger_link"/>
    <origin xyz="0 0.03 0.2" rpy="0 0 0"/>
    <axis xyz="0 1 0"/>
    <limit lower="0" upper="0.04" effort="20" velocity="0.2"/>
  </joint>
  <link name="finger_link">
    <inertial>
      <origin xyz="0 0.01 0.02"/>
      <mass value="0.1"/>
      <inertia ixx="0.00002" ixy="0" ixz="0" iyy="0.00002" iyz="0" izz="0.00001"/>
    </inertial>
  </link>
  <joint name="tool" type="fixed">
    <parent link="l3"/>
    <child link="tool_frame"/>
    <origin xyz="0 0 0.22" rpy="3.141592653589793 0 0"/>
  </joint>
  <link name="tool_frame"/>
</robot>
