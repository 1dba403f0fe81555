"""The scanner's graph for a lab with a full ROS 2 install: the recorder and the three loop nodes.

    ros2 launch piezo_scanner scanner.launch.py config:=config/voltage.yaml duration_s:=0.25 \\
        namespace:=scanner output:=bags/scan.mcap

Arguments: ``config`` (a ROS 2 params YAML, default the installed config/voltage.yaml),
``duration_s`` (the scan's simulated length, s; the generator's scan.duration_s), ``namespace``
(every node's, topics and clock follow it; empty: the root), ``output`` (the recorder's MCAP file;
it refuses to overwrite one), ``respawn`` (true: a loop node that dies is started again with the
same command, and the loop resumes with it; default false). Plant and controller start the loop
once the recorder hears them too (min_subscribers: 2; the processes start at once, in any order),
and the launch ends by piezo_scanner.ros.launch_rules: exit 0 once the recorder has finished its
file after the scan's last sample; a node that exits with another code (a refusal at start, such
as an existing output) ends it with that node's line and exit 1 (with ``respawn:=true``, a loop
node's exit does not: it is started again).
"""

import os
import secrets

from ament_index_python.packages import get_package_share_directory
from launch.actions import (
    DeclareLaunchArgument,
    LogInfo,
    OpaqueFunction,
    RegisterEventHandler,
    Shutdown,
)
from launch.event_handlers import OnProcessExit
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription
from piezo_scanner.ros.launch_rules import END, LaunchEnd, respawn_on

PACKAGE = "piezo_scanner"
SENDER_ROLES = ("plant", "controller", "generator")
# a restart after the scan's end (launch restarts any exit) starts no loop before the recorder's
# end, which follows the last sample within a second, ends the launch
RESPAWN_DELAY_S = 2.0


class NodeExited(RuntimeError):
    """A node of the graph exited with a code other than 0: ros2 launch exits 1 with this line."""


def _raise(line):
    def fail(context):
        raise NodeExited(line)

    return fail


def exit_handler():
    """The launch's answer to a node's exit (launch_rules.LaunchEnd: the first that ends it)."""
    ending = LaunchEnd()

    def on_exit(event, context):
        respawn = respawn_on(getattr(context, "launch_configurations", {}).get("respawn", "false"))
        verdict = ending.on_exit(event.cmd[0], event.returncode, context.is_shutdown, respawn)
        if verdict is None:
            return None
        what, line = verdict
        if what == END:
            return [LogInfo(msg=line), Shutdown(reason=line)]
        return [OpaqueFunction(function=_raise(line))]

    return on_exit


def generate_launch_description():
    default_config = os.path.join(get_package_share_directory(PACKAGE), "config", "voltage.yaml")
    config = LaunchConfiguration("config")
    namespace = LaunchConfiguration("namespace")
    # each loop node follows the others' ids from the start (docs/protocol.md, senders): a rogue,
    # even one started before the launch, is never followed; a respawned node keeps its id
    senders = {f"senders.{role}_id": secrets.randbits(63) | 1 for role in SENDER_ROLES}
    # respawn:=true: a loop node that dies is started again, RESPAWN_DELAY_S after its exit
    loop_respawn = {"respawn": LaunchConfiguration("respawn"), "respawn_delay": RESPAWN_DELAY_S}
    return LaunchDescription(
        [
            DeclareLaunchArgument("config", default_value=default_config),
            DeclareLaunchArgument("duration_s", default_value="0.25"),
            DeclareLaunchArgument("namespace", default_value=""),
            DeclareLaunchArgument("output", default_value="bags/scan.mcap"),
            DeclareLaunchArgument("respawn", default_value="false"),
            RegisterEventHandler(OnProcessExit(on_exit=exit_handler())),
            Node(
                package=PACKAGE,
                executable="recorder",
                namespace=namespace,
                parameters=[
                    {
                        "output": LaunchConfiguration("output"),
                        "config_file": config,
                        **senders,
                    }
                ],
                output="screen",
            ),
            Node(
                package=PACKAGE,
                executable="raster_generator",
                namespace=namespace,
                parameters=[
                    config,
                    senders,
                    {
                        "scan.duration_s": ParameterValue(
                            LaunchConfiguration("duration_s"), value_type=float
                        )
                    },
                ],
                output="screen",
                **loop_respawn,
            ),
            Node(
                package=PACKAGE,
                executable="pvpf_controller",
                namespace=namespace,
                parameters=[config, senders, {"min_subscribers": 2}],  # the plant, the recorder
                output="screen",
                **loop_respawn,
            ),
            Node(
                package=PACKAGE,
                executable="plant_emulator",
                namespace=namespace,
                parameters=[config, senders, {"min_subscribers": 2}],  # the controller, recorder
                output="screen",
                **loop_respawn,
            ),
        ]
    )
