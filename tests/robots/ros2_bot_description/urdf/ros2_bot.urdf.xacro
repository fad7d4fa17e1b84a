<?xml version="1.0"?>
<!-- Written for duckiesim's tests in the conventions of ROS 2 robot descriptions (Gazebo classic
     with gazebo_ros 2): base_link at the axle with base_footprint below it, wheels on unrotated
     joints with the collision cylinder rotated in the link, the right wheel's axis pointing to -y,
     a chassis inertia Gazebo accepts and MuJoCo does not (A + B < C), duplicate collision names,
     a COLLADA visual, a massless laser mount with a COLLADA collision, a ros2_control block, a sphere caster made frictionless by mu1 = mu2 = 0,
     ROS 2 diff-drive tags and a gpu_ray 270-degree laser with a <pose> inside its link. -->
<robot name="ros2_bot" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:arg name="laser_rate" default="40"/>
  <xacro:property name="wheel_radius" value="0.05"/>
  <xacro:property name="wheel_width" value="0.03"/>
  <xacro:property name="wheel_y" value="0.14"/>

  <xacro:macro name="cylinder_inertia" params="m r h">
    <inertia ixx="${m*(3*r*r+h*h)/12}" ixy="0" ixz="0" iyy="${m*(3*r*r+h*h)/12}" iyz="0" izz="${m*r*r/2}"/>
  </xacro:macro>

  <link name="base_link">
    <visual>
      <geometry><mesh filename="package://ros2_bot_description/meshes/shell.dae"/></geometry>
    </visual>
    <collision name="collision">
      <origin xyz="-0.05 0 0.04" rpy="0 0 0"/>
      <geometry><box size="0.36 0.22 0.1"/></geometry>
    </collision>
    <inertial>
      <origin xyz="-0.05 0 0.04" rpy="0 0 0"/>
      <mass value="4.0"/>
      <!-- written by hand, not from the box: ixx + iyy < izz -->
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.06"/>
    </inertial>
  </link>

  <joint name="base_footprint_joint" type="fixed">
    <parent link="base_link"/>
    <child link="base_footprint"/>
    <origin xyz="0 0 ${-wheel_radius}" rpy="0 0 0"/>
  </joint>
  <link name="base_footprint"/>

  <xacro:macro name="wheel" params="side y axis_y">
    <joint name="${side}_wheel_joint" type="continuous">
      <parent link="base_link"/>
      <child link="${side}_wheel"/>
      <origin xyz="0 ${y} 0" rpy="0 0 0"/>
      <axis xyz="0 ${axis_y} 0"/>
    </joint>
    <link name="${side}_wheel">
      <visual name="visual">
        <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
        <geometry><cylinder radius="${wheel_radius}" length="${wheel_width}"/></geometry>
      </visual>
      <collision name="collision">
        <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
        <geometry><cylinder radius="${wheel_radius}" length="${wheel_width}"/></geometry>
      </collision>
      <inertial>
        <origin xyz="0 0 0" rpy="1.5707963 0 0"/>
        <mass value="0.3"/>
        <xacro:cylinder_inertia m="0.3" r="${wheel_radius}" h="${wheel_width}"/>
      </inertial>
    </link>
  </xacro:macro>
  <xacro:wheel side="left" y="${wheel_y}" axis_y="1"/>
  <xacro:wheel side="right" y="${-wheel_y}" axis_y="-1"/>

  <joint name="caster_joint" type="fixed">
    <parent link="base_link"/>
    <child link="caster"/>
    <origin xyz="-0.19 0 -0.025" rpy="0 0 0"/>
  </joint>
  <link name="caster">
    <collision name="collision">
      <geometry><sphere radius="0.025"/></geometry>
    </collision>
    <inertial>
      <mass value="0.05"/>
      <inertia ixx="1.25e-5" ixy="0" ixz="0" iyy="1.25e-5" iyz="0" izz="1.25e-5"/>
    </inertial>
  </link>

  <joint name="laser_mount_joint" type="fixed">
    <parent link="base_link"/>
    <child link="laser_mount"/>
    <origin xyz="0.08 0 0.09" rpy="0 0 0"/>
  </joint>
  <link name="laser_mount">
    <collision>
      <geometry><mesh filename="package://ros2_bot_description/meshes/shell.dae" scale="0.2 0.2 0.2"/></geometry>
    </collision>
  </link>
  <joint name="laser_joint" type="fixed">
    <parent link="laser_mount"/>
    <child link="laser_frame"/>
    <origin xyz="0 0 0.02" rpy="0 0 0"/>
  </joint>
  <link name="laser_frame">
    <collision name="collision">
      <geometry><cylinder radius="0.03" length="0.04"/></geometry>
    </collision>
    <inertial>
      <mass value="0.2"/>
      <inertia ixx="7e-5" ixy="0" ixz="0" iyy="7e-5" iyz="0" izz="9e-5"/>
    </inertial>
  </link>

  <ros2_control name="GazeboSystem" type="system">
    <hardware>
      <plugin>gazebo_ros2_control/GazeboSystem</plugin>
    </hardware>
    <joint name="left_wheel_joint">
      <command_interface name="velocity"><param name="min">-10</param><param name="max">10</param></command_interface>
      <state_interface name="velocity"/>
      <state_interface name="position"/>
    </joint>
    <joint name="right_wheel_joint">
      <command_interface name="velocity"><param name="min">-10</param><param name="max">10</param></command_interface>
      <state_interface name="velocity"/>
      <state_interface name="position"/>
    </joint>
  </ros2_control>

  <gazebo reference="caster">
    <mu1>0.0</mu1>
    <mu2>0.0</mu2>
  </gazebo>

  <gazebo>
    <plugin name="diff_drive" filename="libgazebo_ros_diff_drive.so">
      <ros>
        <namespace>/</namespace>
      </ros>
      <update_rate>50</update_rate>
      <left_joint>left_wheel_joint</left_joint>
      <right_joint>right_wheel_joint</right_joint>
      <wheel_separation>0.28</wheel_separation>
      <wheel_diameter>0.1</wheel_diameter>
      <max_wheel_torque>20</max_wheel_torque>
      <max_wheel_acceleration>1.0</max_wheel_acceleration>
      <publish_odom>true</publish_odom>
      <publish_odom_tf>true</publish_odom_tf>
      <publish_wheel_tf>false</publish_wheel_tf>
      <odometry_frame>odom</odometry_frame>
      <robot_base_frame>base_footprint</robot_base_frame>
    </plugin>
  </gazebo>

  <gazebo reference="laser_frame">
    <sensor name="utm_laser" type="gpu_ray">
      <pose>0.01 0 0.005 0 0 0</pose>
      <always_on>true</always_on>
      <visualize>false</visualize>
      <update_rate>$(arg laser_rate)</update_rate>
      <ray>
        <scan>
          <horizontal>
            <samples>1081</samples>
            <resolution>1</resolution>
            <min_angle>-2.35619449</min_angle>
            <max_angle>2.35619449</max_angle>
          </horizontal>
        </scan>
        <range>
          <min>0.1</min>
          <max>30.0</max>
          <resolution>0.001</resolution>
        </range>
        <noise>
          <type>gaussian</type>
          <mean>0.0</mean>
          <stddev>0.01</stddev>
        </noise>
      </ray>
      <plugin name="laser_controller" filename="libgazebo_ros_ray_sensor.so">
        <ros>
          <remapping>~/out:=scan</remapping>
        </ros>
        <output_type>sensor_msgs/LaserScan</output_type>
        <frame_name>laser_frame</frame_name>
      </plugin>
    </sensor>
  </gazebo>
</robot>
