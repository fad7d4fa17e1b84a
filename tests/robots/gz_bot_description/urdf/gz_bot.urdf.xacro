<?xml version="1.0"?>
<!-- Written for duckiesim's tests in the conventions of Gazebo Sim (gz) robot descriptions: the
     diff-drive system (gz-sim-diff-drive-system) with wheel_radius and max_linear_acceleration,
     gpu_lidar / lidar sensors with <lidar> blocks, two lasers (a full-turn one from -pi to pi, whose
     two ends are one direction, and a rear 180-degree one mounted upside down facing back, by a degrees pose), an OBJ collision
     and visual mesh, wheel links without inertial, a root link without inertial. -->
<robot name="gz_bot" xmlns:xacro="http://www.ros.org/wiki/xacro">
  <xacro:property name="wheel_radius" value="0.08"/>
  <xacro:property name="wheel_y" value="0.21"/>

  <link name="base_link"/>

  <joint name="chassis_joint" type="fixed">
    <parent link="base_link"/>
    <child link="chassis"/>
    <origin xyz="0 0 0.12" rpy="0 0 0"/>
  </joint>
  <link name="chassis">
    <visual>
      <geometry><mesh filename="package://gz_bot_description/meshes/chassis.obj"/></geometry>
    </visual>
    <collision>
      <geometry><mesh filename="package://gz_bot_description/meshes/chassis.obj"/></geometry>
    </collision>
    <inertial>
      <mass value="12.0"/>
      <inertia ixx="0.13" ixy="0" ixz="0" iyy="0.26" iyz="0" izz="0.37"/>
    </inertial>
  </link>

  <xacro:macro name="wheel" params="side y">
    <joint name="${side}_wheel_joint" type="continuous">
      <parent link="chassis"/>
      <child link="${side}_wheel_link"/>
      <origin xyz="0.05 ${y} -0.04" rpy="-1.5707963 0 0"/>
      <axis xyz="0 0 1"/>
    </joint>
    <link name="${side}_wheel_link">
      <collision>
        <geometry><cylinder radius="${wheel_radius}" length="0.04"/></geometry>
      </collision>
    </link>
  </xacro:macro>
  <xacro:wheel side="left" y="${wheel_y}"/>
  <xacro:wheel side="right" y="${-wheel_y}"/>

  <joint name="caster_joint" type="fixed">
    <parent link="chassis"/>
    <child link="caster_link"/>
    <origin xyz="-0.2 0 -0.09" rpy="0 0 0"/>
  </joint>
  <link name="caster_link">
    <collision>
      <geometry><sphere radius="0.03"/></geometry>
    </collision>
    <inertial>
      <mass value="0.1"/>
      <inertia ixx="3.6e-5" ixy="0" ixz="0" iyy="3.6e-5" iyz="0" izz="3.6e-5"/>
    </inertial>
  </link>

  <joint name="front_lidar_joint" type="fixed">
    <parent link="chassis"/>
    <child link="front_lidar_link"/>
    <origin xyz="0.18 0 0.09" rpy="0 0 0"/>
  </joint>
  <link name="front_lidar_link">
    <collision>
      <geometry><cylinder radius="0.035" length="0.05"/></geometry>
    </collision>
    <inertial>
      <mass value="0.17"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>
    </inertial>
  </link>

  <joint name="rear_lidar_joint" type="fixed">
    <parent link="chassis"/>
    <child link="rear_lidar_link"/>
    <origin xyz="-0.22 0 0.08" rpy="0 0 0"/>
  </joint>
  <link name="rear_lidar_link">
    <inertial>
      <mass value="0.1"/>
      <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>
    </inertial>
  </link>

  <gazebo>
    <plugin filename="gz-sim-diff-drive-system" name="gz::sim::systems::DiffDrive">
      <left_joint>left_wheel_joint</left_joint>
      <right_joint>right_wheel_joint</right_joint>
      <wheel_separation>0.42</wheel_separation>
      <wheel_radius>0.08</wheel_radius>
      <max_linear_acceleration>0.5</max_linear_acceleration>
      <odom_publish_frequency>20</odom_publish_frequency>
      <topic>cmd_vel</topic>
      <frame_id>odom</frame_id>
      <child_frame_id>base_link</child_frame_id>
    </plugin>
  </gazebo>

  <gazebo reference="front_lidar_link">
    <sensor name="front_lidar" type="gpu_lidar">
      <gz_frame_id>front_lidar_link</gz_frame_id>
      <topic>scan</topic>
      <update_rate>10</update_rate>
      <always_on>true</always_on>
      <lidar>
        <scan>
          <horizontal>
            <samples>720</samples>
            <resolution>1</resolution>
            <min_angle>-3.14159265</min_angle>
            <max_angle>3.14159265</max_angle>
          </horizontal>
          <vertical>
            <samples>1</samples>
            <min_angle>0</min_angle>
            <max_angle>0</max_angle>
          </vertical>
        </scan>
        <range>
          <min>0.2</min>
          <max>12.0</max>
          <resolution>0.01</resolution>
        </range>
        <noise>
          <type>gaussian</type>
          <mean>0.0</mean>
          <stddev>0.015</stddev>
        </noise>
      </lidar>
    </sensor>
  </gazebo>

  <gazebo reference="rear_lidar_link">
    <sensor name="rear_lidar" type="lidar">
      <pose degrees="true">0 0 0 180 0 180</pose>
      <update_rate>20</update_rate>
      <lidar>
        <scan>
          <horizontal>
            <samples>181</samples>
            <min_angle>-1.5707963</min_angle>
            <max_angle>1.5707963</max_angle>
          </horizontal>
        </scan>
        <range>
          <min>0.05</min>
          <max>8.0</max>
        </range>
        <noise>
          <type>gaussian</type>
          <mean>0.0</mean>
          <stddev>0.02</stddev>
        </noise>
      </lidar>
    </sensor>
  </gazebo>
</robot>
