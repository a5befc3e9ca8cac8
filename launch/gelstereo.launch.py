"""Launches the gelstereo daemon as a ROS 2 node.

    ros2 launch launch/gelstereo.launch.py config:=/etc/gelstereo/thumb.toml \\
        namespace:=/hand node:=thumb params_file:=thumb.yaml \\
        ros_args:="-p image_rate_hz:=5 -r markers:=/hand/thumb/points"

gelstereo is a plain binary, not a colcon package, so this runs it with ExecuteProcess (plain
`launch`, no launch_ros) and passes the node's name and namespace the way ros2 launch passes
them to any node: `gelstereo run --config CONFIG --ros-args -r __ns:=NS -r __node:=NODE
[--params-file FILE] ROS_ARGS...`. `ros2 launch` has no `--ros-args` of its own for a launch
file, so the rest of a node's ROS arguments come in `ros_args`, split as a shell would split
them (a leading `--ros-args` is optional).
"""
import shlex

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration

ARGUMENTS = [
    ("config", "/etc/gelstereo/daemon.toml", "daemon configuration (TOML)"),
    ("namespace", "/", "ROS namespace of the node"),
    ("node", "gelstereo", "node name"),
    ("params_file", "", "a ROS parameter file (`NODE: ros__parameters:` YAML), above the TOML"),
    ("ros_args", "", "more ROS arguments for the node, as after --ros-args: "
                     "\"-p image_rate_hz:=5 -r markers:=/hand/thumb/points\""),
    ("executable", "gelstereo", "the gelstereo binary (on PATH by default)"),
]


def command(get):
    """The daemon's command line from the launch arguments (`get(name)` gives one)."""
    cmd = [get("executable"), "run", "--config", get("config"),
           "--ros-args", "-r", "__ns:=" + get("namespace"), "-r", "__node:=" + get("node")]
    if get("params_file"):
        cmd += ["--params-file", get("params_file")]
    try:
        extra = shlex.split(get("ros_args"))
    except ValueError as e:
        raise ValueError(f"launch argument ros_args {get('ros_args')!r}: {e}") from None
    if extra[:1] == ["--ros-args"]:
        extra = extra[1:]
    return cmd + extra


def _daemon(context):
    def get(name):
        return LaunchConfiguration(name).perform(context)
    return [ExecuteProcess(
        cmd=command(get),
        name="gelstereo",
        output="screen",
        # SIGINT first (the daemon drains and closes its MCAP file), then SIGTERM.
        sigterm_timeout="10",
    )]


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(n, default_value=d, description=text) for n, d, text in ARGUMENTS]
        + [OpaqueFunction(function=_daemon)])
