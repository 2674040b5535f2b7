<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>pv_thermal_matcher</name>
  <version>0.1.0</version>
  <description>
    Near-real-time sparse matching of UAV thermal infrared images of photovoltaic power stations by
    point and line feature fusion (SIFT on background blocks, LSD/LBD lines on PV blocks, the
    paper's mismatch criteria), with incremental aerial triangulation in GTSAM.
  </description>
  <maintainer email="maintainers@pv-thermal-matcher.invalid">pv_thermal_matcher maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>pv_thermal_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>gtsam</exec_depend>
  <exec_depend>python3-mcap</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
