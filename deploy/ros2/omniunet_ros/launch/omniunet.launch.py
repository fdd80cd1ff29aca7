"""Launch the OmniUnet node with the parameters file, remapped to the RealSense and Optris
driver topics (defaults: realsense2_camera with align_depth, optris_drivers2)."""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from omniunet_edge.ros.messages import DRIVER_TOPICS


def generate_launch_description() -> LaunchDescription:
    params = Path(get_package_share_directory("omniunet_ros")) / "config" / "omniunet.yaml"
    args = [
        DeclareLaunchArgument("params_file", default_value=str(params)),
        DeclareLaunchArgument("image", default_value=DRIVER_TOPICS["rgb"]),
        DeclareLaunchArgument("depth", default_value=DRIVER_TOPICS["depth"]),
        DeclareLaunchArgument("thermal", default_value=DRIVER_TOPICS["thermal"]),
    ]
    node = Node(
        package="omniunet_ros",
        executable="omniunet_node",
        name="omniunet",
        parameters=[LaunchConfiguration("params_file")],
        remappings=[
            ("image", LaunchConfiguration("image")),
            ("depth", LaunchConfiguration("depth")),
            ("thermal", LaunchConfiguration("thermal")),
        ],
        output="screen",
        respawn=True,
        respawn_delay=2.0,
    )
    return LaunchDescription([*args, node])
