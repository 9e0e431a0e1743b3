<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>wasser_agent</name>
  <version>0.1.0</version>
  <description>Wasser robot agent: EKF belief estimator, Wasserstein consensus and formation laws, chance-constrained CBF-QP safety filter, and the per-robot ROS 2 node.</description>
  <maintainer email="engineering@wasser-robotics.org">Wasser engineering</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>wasser_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>rosidl_parser</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-filterpy</exec_depend>
  <exec_depend>python3-osqp</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
