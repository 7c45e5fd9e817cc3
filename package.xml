<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>anyvisloc_ros</name>
  <version>0.1.0</version>
  <description>
    GNSS-free UAV visual localization against a geo-referenced 2.5D reference map
    (orthophoto + DSM), following the AnyVisLoc benchmark: tile retrieval, local
    feature matching and DSM-backed PnP. Publishes NavSatFix and
    PoseWithCovarianceStamped for a flight-controller EKF.
  </description>
  <maintainer email="dev@anyvisloc.invalid">anyvisloc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>domain_coordinator</exec_depend>
  <!-- anyvisloc fly's camera simulator publishes /clock. -->
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-pyproj</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-rasterio</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- A pip key of rosdistro's rosdep/python.yaml. -->
  <exec_depend>python3-onnxruntime-pip</exec_depend>
  <!-- rosbags, mcap, mcap-ros2-support and pymavlink have no rosdep key in ros/rosdistro (a key that
       resolves to nothing makes `rosdep install` fail): pip installs them from setup.py (README). -->
  <!-- The geoid grid for NavSatFix/MSL altitudes (egm96_15.gtx): Debian's proj-data, `make geoid`. -->

  <test_depend>ament_copyright</test_depend>
  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
