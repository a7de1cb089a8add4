<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>timo_live</name>
  <version>0.1.0</version>
  <description>Live view of the Timoshenko manipulator twin: the bridge node timo_live serves the twin's topics, the nodes' parameters and the plant's services to Foxglove (and PlotJuggler, Lichtblick) over the Foxglove WebSocket protocol, with foxglove-sdk.</description>
  <maintainer email="timo@example.com">Timoshenko twin maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>timo_msgs_py</exec_depend>
  <exec_depend>timo_recorder</exec_depend>
  <!-- foxglove-sdk (PyPI) has no rosdep key: pip install it from requirements/runtime.txt. -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
