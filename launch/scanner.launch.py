"""The scanner's graph for a lab with a full ROS 2 install: the three loop nodes and the recorder.

    ros2 launch piezo_scanner scanner.launch.py config:=config/voltage.yaml duration_s:=0.25 \\
        namespace:=scanner output:=bags/scan.mcap

Arguments: ``config`` (a ROS 2 params YAML, default the installed config/voltage.yaml),
``duration_s`` (the scan's simulated length, s; the generator's scan.duration_s), ``namespace``
(every node's, topics and clock follow it; empty: the root), ``output`` (the recorder's MCAP file;
it refuses to overwrite one). With a recorder, plant and controller wait for two subscribers
(min_subscribers: 2), so that it hears the first samples too.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

PACKAGE = "piezo_scanner"


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory(PACKAGE), "config", "voltage.yaml")
    config = LaunchConfiguration("config")
    namespace = LaunchConfiguration("namespace")
    return LaunchDescription(
        [
            DeclareLaunchArgument("config", default_value=default_config),
            DeclareLaunchArgument("duration_s", default_value="0.25"),
            DeclareLaunchArgument("namespace", default_value=""),
            DeclareLaunchArgument("output", default_value="bags/scan.mcap"),
            Node(
                package=PACKAGE,
                executable="recorder",
                namespace=namespace,
                parameters=[{"output": LaunchConfiguration("output"), "config_file": config}],
                output="screen",
            ),
            Node(
                package=PACKAGE,
                executable="raster_generator",
                namespace=namespace,
                parameters=[
                    config,
                    {
                        "scan.duration_s": ParameterValue(
                            LaunchConfiguration("duration_s"), value_type=float
                        )
                    },
                ],
                output="screen",
            ),
            Node(
                package=PACKAGE,
                executable="pvpf_controller",
                namespace=namespace,
                parameters=[config, {"min_subscribers": 2}],
                output="screen",
            ),
            Node(
                package=PACKAGE,
                executable="plant_emulator",
                namespace=namespace,
                parameters=[config, {"min_subscribers": 2}],
                output="screen",
            ),
        ]
    )
