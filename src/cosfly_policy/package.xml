<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>cosfly_policy</name>
  <version>0.1.0</version>
  <description>CosFly-VLA model, baselines, feasibility clamp, receding-horizon controller, training recipe and the tracker node.</description>
  <maintainer email="maintainers@cosfly.dev">CosFly maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>cosfly_msgs</exec_depend>
  <exec_depend>cosfly_sim</exec_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
