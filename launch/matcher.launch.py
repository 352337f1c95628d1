"""Launch stfm_ros matcher_node with config/matcher.yaml (needs a ROS 2 install with launch_ros).

    ros2 launch stfm_ros matcher.launch.py image0:=/left/image_rect image1:=/right/image_rect \
        camera_info0:=/left/camera_info camera_info1:=/right/camera_info mode:=student
    ros2 launch stfm_ros matcher.launch.py mode:=frontend weights:=sift image:=/camera/image_rect \
        camera_info:=/camera/camera_info base_frame:=base_link
"""

import os  # noqa: I001  (ruff takes `launch` for this repository's launch/ folder)

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

# student / teacher inputs, then the frontend mode's single camera
INPUTS = ("image0", "image1", "camera_info0", "camera_info1", "depth0", "depth1", "image", "camera_info", "depth")


def generate_launch_description() -> LaunchDescription:
    config = os.path.join(get_package_share_directory("stfm_ros"), "config", "matcher.yaml")
    arguments = [DeclareLaunchArgument(name, default_value=name, description=f"topic remapped to {name}")
                 for name in INPUTS]
    arguments += [
        DeclareLaunchArgument("mode", default_value="student", description="student | teacher | frontend"),
        DeclareLaunchArgument("weights", default_value="", description="checkpoint path ('' = embedded, sift = SIFT)"),
        DeclareLaunchArgument("odom_frame", default_value="stfm_odom",
                              description="frontend: frame_id of odometry, parent on /tf (REP 103 axes)"),
        DeclareLaunchArgument("base_frame", default_value="",
                              description="frontend: the frame odometry and /tf give ('' = the camera frame)"),
        DeclareLaunchArgument("params_file", default_value=config, description="parameter file"),
    ]
    node = Node(
        package="stfm_ros",
        executable="matcher_node",
        name="matcher_node",
        output="screen",
        parameters=[LaunchConfiguration("params_file"),
                    {"mode": LaunchConfiguration("mode"), "weights": LaunchConfiguration("weights"),
                     "odom_frame": LaunchConfiguration("odom_frame"),
                     "base_frame": LaunchConfiguration("base_frame")}],
        remappings=[(name, LaunchConfiguration(name)) for name in INPUTS],
    )
    return LaunchDescription([*arguments, node])
