"""Serve a trained policy to a robot through a robot mapping, on a full ROS 2 Jazzy install.

    ros2 launch cq2l_ros robot_policy.launch.py checkpoint:=/path/to/checkpoint.json \
        mapping_file:=/path/to/my_robot.yaml namespace:=robot1 use_sim_time:=false

One policy_node: it subscribes the mapping's observation topics and publishes its commands
(relative topic names resolve in ``namespace``), with the mapping's safety rules (``max_age``
watchdog, safe command, the mapping checked against the live robot). The parameters are
computed once the launch arguments are known, so each is a plain value launch_ros writes as it
is (``use_sim_time`` a bool, not the string 'true').
"""

from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription

TRUE = ("true", "1", "yes", "on")
FALSE = ("false", "0", "no", "off")


def flag(name: str, text: str) -> bool:
    """A launch argument's text as a bool; ``ValueError`` naming it for anything else."""
    value = text.strip().lower()
    if value not in TRUE + FALSE:
        raise ValueError(f"launch argument {name}: must be true or false, got {text!r}")
    return value in TRUE


def policy_nodes(context) -> list[Node]:
    """policy_node in the namespace, with the mapping, checkpoint and clock chosen."""
    def arg(name: str) -> str:
        return LaunchConfiguration(name).perform(context)

    params = {"mapping_file": arg("mapping_file"), "checkpoint": arg("checkpoint"),
              "use_sim_time": flag("use_sim_time", arg("use_sim_time"))}
    return [Node(package="cq2l_ros", executable="policy_node", name="policy_node", namespace=arg("namespace"),
                 output="screen", parameters=[params])]


def generate_launch_description() -> LaunchDescription:
    """The launch arguments, then the node."""
    return LaunchDescription([
        DeclareLaunchArgument("mapping_file", default_value="robot_cartpole.yaml",
                              description="robot mapping YAML (a bare name is also looked up in the package's "
                                          "config folder)"),
        DeclareLaunchArgument("checkpoint", default_value="",
                              description="checkpoint JSON to serve ('' = the newest model on cq2l/policy_model)"),
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the node and its topics"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="take time from /clock"),
        OpaqueFunction(function=policy_nodes),
    ])
