<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>stfm_ros</name>
  <version>0.1.0</version>
  <description>
    Online dense feature matching between two image streams with 3DG-STFM
    (RGB student, optional RGB-D teacher): matches, relative pose and diagnostics.
  </description>
  <maintainer email="stfm@example.com">stfm maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- ROS packages (in a pip-only venv these come from the ros-jazzy-* wheels). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>  <!-- the launch file finds config/ with it -->

  <!-- Python dependencies of the node and the replay as rosdep keys, the same set as requirements.txt.
       python3-numpy, python3-opencv, python3-yaml and python3-tqdm are system-package keys (apt).
       python3-torch and python3-rosbags-pip are pip-backed keys (PyTorch and rosbags are not packaged
       for every distribution); the pinned versions live in requirements.txt. Training, evaluation and
       the learned peers are pip extras (setup.py: .[train], .[eval], .[peers]), not run dependencies. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-opencv</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <!-- The suite also runs the extras (requirements-test.txt, requirements-peers.txt); of those only
       these have rosdep keys. -->
  <test_depend>python3-matplotlib</test_depend>
  <test_depend>python3-h5py</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
