<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!-- The TFMessage interface of ros2/geometry2's tf2_msgs (Jazzy), for a pip-only venv that has no
     tf2_msgs wheel: same package name, same message definition, so the type hash matches and real
     tf2 listeners receive what the node broadcasts. With a ROS install, its tf2_msgs is used instead. -->
<package format="3">
  <name>tf2_msgs</name>
  <version>0.36.14</version>
  <description>tf2_msgs/msg/TFMessage only, built from the rosidl wheels (scripts/build_tf2_msgs.sh).</description>
  <maintainer email="stfm@example.com">stfm</maintainer>
  <license>BSD-3-Clause</license>
  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>geometry_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
