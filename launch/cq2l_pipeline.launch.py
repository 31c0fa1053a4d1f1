"""The main job's pipeline on a full ROS 2 Jazzy install.

    ros2 launch cq2l_ros cq2l_pipeline.launch.py env:=cartpole bag:=/path/to/bag

trainer_node (from the bag, then live cq2l/transitions) -> cq2l/policy_model -> policy_node
-> gym_bridge_node. Unlike ``cq2l demo`` (which waits for training to finish before it
evaluates), the bridge here starts at once and plays through whatever model the policy has,
so the episodes show the policy improving as models arrive.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration, PythonExpression
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

from launch import LaunchDescription


def generate_launch_description() -> LaunchDescription:
    """Trainer, policy and bridge with the chosen environment's parameter file."""
    share = Path(get_package_share_directory("cq2l_ros"))
    env = LaunchConfiguration("env")
    params = PythonExpression(["'", str(share / "config"), "/' + '", env, "' + '.yaml'"])
    bag = LaunchConfiguration("bag")
    return LaunchDescription([
        DeclareLaunchArgument("env", default_value="cartpole", description="cartpole | acrobot | mountaincar"),
        DeclareLaunchArgument("bag", description="rosbag2 bag of transitions to train from"),
        DeclareLaunchArgument("episodes", default_value="10", description="evaluation episodes"),
        Node(package="cq2l_ros", executable="trainer_node", name="trainer_node", output="screen",
             parameters=[params, {"bags": [bag]}]),
        Node(package="cq2l_ros", executable="policy_node", name="policy_node", output="screen",
             parameters=[params]),
        Node(package="cq2l_ros", executable="gym_bridge_node", name="gym_bridge_node", output="screen",
             parameters=[params, {"episodes": ParameterValue(LaunchConfiguration("episodes"), value_type=int)}]),
    ])
