<?xml version="1.0"?>
<!-- mybot: the seed's small differential-drive robot (SUMMARY.md), with its hokuyo laser. -->
<robot name="mybot" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="samples" default="720"/>
  <xacro:arg name="laser_rate" default="40"/>
  <xacro:arg name="laser_stddev" default="0.01"/>

  <xacro:property name="chassis_length" value="0.4"/>
  <xacro:property name="chassis_width" value="0.2"/>
  <xacro:property name="chassis_height" value="0.1"/>
  <xacro:property name="chassis_mass" value="10"/>
  <xacro:property name="wheel_radius" value="0.1"/>
  <xacro:property name="wheel_width" value="0.05"/>
  <xacro:property name="wheel_mass" value="5"/>
  <xacro:property name="wheel_x" value="0.1"/>
  <xacro:property name="wheel_y" value="0.15"/>
  <xacro:property name="caster_radius" value="0.05"/>
  <xacro:property name="caster_mass" value="0.5"/>

  <xacro:include filename="$(dirname)/macros.xacro"/>
  <xacro:include filename="$(dirname)/mybot.gazebo"/>

  <!-- Ground-level root link: its pose is the robot's 2D pose (base_link in duckiesim's frames). -->
  <link name="footprint"/>
  <joint name="base_joint" type="fixed">
    <parent link="footprint"/>
    <child link="chassis"/>
    <origin xyz="0 0 ${wheel_radius}" rpy="0 0 0"/>
  </joint>

  <link name="chassis">
    <collision>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="${chassis_length} ${chassis_width} ${chassis_height}"/></geometry>
    </collision>
    <visual>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><box size="${chassis_length} ${chassis_width} ${chassis_height}"/></geometry>
    </visual>
    <inertial>
      <origin xyz="0 0 0" rpy="0 0 0"/>
      <mass value="${chassis_mass}"/>
      <xacro:box_inertia m="${chassis_mass}" x="${chassis_length}" y="${chassis_width}" z="${chassis_height}"/>
    </inertial>
  </link>

  <link name="caster_wheel">
    <collision>
      <geometry><sphere radius="${caster_radius}"/></geometry>
    </collision>
    <visual>
      <geometry><sphere radius="${caster_radius}"/></geometry>
    </visual>
    <inertial>
      <mass value="${caster_mass}"/>
      <xacro:sphere_inertia m="${caster_mass}" r="${caster_radius}"/>
    </inertial>
  </link>
  <joint name="caster_joint" type="fixed">
    <parent link="chassis"/>
    <child link="caster_wheel"/>
    <origin xyz="-0.15 0 -0.05" rpy="0 0 0"/>
  </joint>

  <xacro:wheel side="left" y_offset="${wheel_y}"/>
  <xacro:wheel side="right" y_offset="${-wheel_y}"/>

  <link name="camera">
    <collision><geometry><box size="0.05 0.05 0.05"/></geometry></collision>
    <visual><geometry><box size="0.05 0.05 0.05"/></geometry></visual>
    <inertial>
      <mass value="0.1"/>
      <xacro:box_inertia m="0.1" x="0.05" y="0.05" z="0.05"/>
    </inertial>
  </link>
  <joint name="camera_joint" type="fixed">
    <parent link="chassis"/>
    <child link="camera"/>
    <origin xyz="0.2 0 0" rpy="0 0 0"/>
  </joint>

  <link name="hokuyo">
    <collision><geometry><box size="0.1 0.1 0.1"/></geometry></collision>
    <visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual>
    <inertial>
      <mass value="0.1"/>
      <xacro:box_inertia m="0.1" x="0.1" y="0.1" z="0.1"/>
    </inertial>
  </link>
  <joint name="hokuyo_joint" type="fixed">
    <parent link="chassis"/>
    <child link="hokuyo"/>
    <origin xyz="0.15 0 0.1" rpy="0 0 0"/>
  </joint>
</robot>
