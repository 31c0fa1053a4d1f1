# The simulated MountainCar robot and a policy serving it through config/robot_mountaincar.yaml.
# gym_bridge_node --ros-args --params-file config/robot_mountaincar_params.yaml
# policy_node --ros-args --params-file config/robot_mountaincar_params.yaml -p checkpoint:=model.json
gym_bridge_node:
  ros__parameters:
    env_id: MountainCar-v0
    interface: robot                                # joint_states, reward, episode_end out; cmd in
    rate_hz: 100.0                                  # faster than MountainCar's 30 Hz rendering rate
    command_type: std_msgs/msg/Float64MultiArray    # data[0]: the push, -1, 0 or +1
    episodes: 10

policy_node:
  ros__parameters:
    mapping_file: robot_mountaincar.yaml            # a bare name: looked up in the package's config folder too
