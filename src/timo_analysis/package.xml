<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>timo_analysis</name>
  <version>0.1.0</version>
  <description>Analysis of Timoshenko twin runs: metrics and the paper's figures from bags and offline runs.</description>
  <maintainer email="timo@example.com">Timoshenko twin maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>timo_recorder</exec_depend>
  <exec_depend>timo_msgs_py</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-yaml</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
