<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wasser_eval</name>
  <version>0.1.0</version>
  <description>Wasser evaluation: metrics over trajectories, the MCAP (rosbag2) recorder node, bag reading and scoring.</description>
  <maintainer email="engineering@wasser-robotics.org">Wasser engineering</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>wasser_msgs</exec_depend>
  <exec_depend>wasser_sim</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <!-- PyPI only (requirements.txt): foxglove-sdk serves the team to the Foxglove app -->
  <exec_depend>python3-foxglove-sdk-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
