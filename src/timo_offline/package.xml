<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>timo_offline</name>
  <version>0.1.0</version>
  <description>Offline runs of the Timoshenko manipulator twin: scenario files, the one-process closed loop (the reference the ROS graph is tested against) and its compiled batch twin, sweeps.</description>
  <maintainer email="timo@example.com">Timoshenko twin maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>timo_sim_node</exec_depend>
  <exec_depend>timo_controller_node</exec_depend>
  <exec_depend>timo_msgs_py</exec_depend>
  <exec_depend>timo_bringup</exec_depend>
  <!-- sweeps: metrics of each run (timo_analysis.report) and plots -->
  <exec_depend>timo_analysis</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- dask, distributed, pyarrow, threadpoolctl (timo sweep): pip install them from
       requirements/runtime.txt, as mcap for the recorder -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
