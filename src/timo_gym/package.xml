<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>timo_gym</name>
  <version>0.1.0</version>
  <description>The Timoshenko manipulator twin as a Gymnasium environment (one env and a natively batched vector env on the compiled plant, with domain randomisation), and a trained MLP policy run as a controller plug-in.</description>
  <maintainer email="timo@example.com">Timoshenko twin maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>timo_sim_node</exec_depend>
  <exec_depend>timo_controller_node</exec_depend>
  <exec_depend>timo_msgs_py</exec_depend>
  <exec_depend>timo_offline</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- gymnasium, numba: pip install them from requirements/runtime.txt -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
