<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>timo_bringup</name>
  <version>0.1.0</version>
  <description>Bringup of the Timoshenko manipulator twin: the paper's scenario parameters, the launch file and the bringup without ros2 launch.</description>
  <maintainer email="timo@example.com">Timoshenko twin maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>timo_msgs_py</exec_depend>
  <exec_depend>timo_sim_node</exec_depend>
  <exec_depend>timo_controller_node</exec_depend>
  <exec_depend>timo_recorder</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- on a full ROS 2 install these run launch/twin.launch.py -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
