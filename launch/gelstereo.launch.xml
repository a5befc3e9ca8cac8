<!-- Launches the gelstereo daemon as a ROS 2 node, with the arguments of gelstereo.launch.py:
       ros2 launch launch/gelstereo.launch.xml config:=/etc/gelstereo/thumb.toml namespace:=/hand node:=thumb
         params_file:=thumb.yaml ros_args:="-p image_rate_hz:=5 -r markers:=/hand/thumb/points"
     The command line is built by gelstereo.launch.py (an XML executable cannot split ros_args into
     arguments), which this file includes. -->
<launch>
  <arg name="config" default="/etc/gelstereo/daemon.toml" description="daemon configuration (TOML)"/>
  <arg name="namespace" default="/" description="ROS namespace of the node"/>
  <arg name="node" default="gelstereo" description="node name"/>
  <arg name="params_file" default="" description="a ROS parameter file (`NODE: ros__parameters:` YAML), above the TOML"/>
  <arg name="ros_args" default="" description="more ROS arguments for the node, as after --ros-args"/>
  <arg name="executable" default="gelstereo" description="the gelstereo binary (on PATH by default)"/>
  <include file="$(dirname)/gelstereo.launch.py">
    <arg name="config" value="$(var config)"/>
    <arg name="namespace" value="$(var namespace)"/>
    <arg name="node" value="$(var node)"/>
    <arg name="params_file" value="$(var params_file)"/>
    <arg name="ros_args" value="$(var ros_args)"/>
    <arg name="executable" value="$(var executable)"/>
  </include>
</launch>
