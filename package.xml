<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>teto_ros</name>
  <version>0.1.0</version>
  <description>Live event-camera motion estimation (TETO: tracking events with teacher observations) for ROS 2: decoding of event_camera_msgs packets, motion/flow estimation nodes, bag tools.</description>
  <maintainer email="teto-ros@example.com">teto_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_python</buildtool_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>event_camera_msgs</exec_depend>

  <!-- Python dependencies with rosdep keys. Pip-only dependencies (torch==2.13.0,
       opencv-python-headless where python3-opencv is not wanted, rosbags, mcap,
       tensorboardX) are
       pinned in requirements.txt: `pip install -r requirements.txt`. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
