# The simulated CartPole robot and a policy serving it through config/robot_cartpole.yaml.
# gym_bridge_node --ros-args --params-file config/robot_cartpole_params.yaml
# policy_node --ros-args --params-file config/robot_cartpole_params.yaml -p checkpoint:=model.json
gym_bridge_node:
  ros__parameters:
    env_id: CartPole-v0
    interface: robot                     # joint_states out at rate_hz, cmd in
    rate_hz: 50.0                        # real time: CartPole's 0.02 s step
    command_type: std_msgs/msg/Float64   # the push, -1..1 of 10 N
    episodes: 10

policy_node:
  ros__parameters:
    mapping_file: robot_cartpole.yaml    # a bare name: looked up in the package's config folder too
    # disagreement_threshold: 15.0       # the safe command when A and B differ by more on the greedy
    #   action's value (default: never). Choose it from the training data, e.g. a high percentile of
    #   the spread over its observations (a CartPole policy trained on the bundled bag: median 1.3,
    #   99th percentile 14 at Q about 78; on states 5x the data's: median 23).
