<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>packitin_core</name>
  <version>0.1.0</version>
  <description>The world model every PackItIn node shares: the Panda and its tool, the object catalogue, scenes, MuJoCo world building, trajectory tracking, pose and footprint checks, scene messages and rclpy helpers.</description>
  <maintainer email="maintainers@packitin.dev">PackItIn maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>packitin_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- mujoco has no rosdep key: pip install mujoco (see the README) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
