# The gym bridge's simulated CartPole robot (gym_bridge_node, interface: robot) as a robot mapping
# (format: cq2l_ros/robot/mapping.py). Used by policy_node (mapping_file) to serve a policy through
# the robot's own topics, and by `cq2l` to build transitions from a bag of them.
# The nodes' parameters are in robot_cartpole_params.yaml beside this file: a ROS parameter file
# cannot hold a mapping (rcl refuses lists of mappings).
observation:
  inputs:
    - topic: joint_states
      type: sensor_msgs/msg/JointState
      # x, x_dot, theta, theta_dot: CartPole-v0's observation, in its order and units (m, m/s, rad, rad/s)
      fields: [position.cart, velocity.cart, position.pole, velocity.pole]
  max_age: 0.1            # seconds (5 ticks at 50 Hz); an older observation gets the safe command
command:
  topic: cmd
  type: std_msgs/msg/Float64
  actions:                # the push as a fraction of CartPole's 10 N
    - {data: -1.0}        # action 0: push left
    - {data: 1.0}         # action 1: push right
  tolerance: 0.5          # a logged command within 0.5 of an entry is that action; farther is dropped
  safe: {data: 0.0}       # no push
  # What the robot applied: the push it reports as the cart's effort (N, 10 per unit of command);
  # the action labels of a log come from it (else from the cmd topic under zero-order hold).
  applied: {topic: joint_states, type: sensor_msgs/msg/JointState, field: effort.cart, scale: 10.0}
reward: "1.0"             # CartPole-v0: 1 per step, the terminating one included
# CartPole-v0's termination: |theta| > 12 degrees or |x| > 2.4 m (the 200-step limit is a
# truncation, which the episode topic marks)
done: "abs(nx2) > 0.20943951023931953 or abs(nx0) > 2.4"
episode: {topic: episode, type: std_msgs/msg/UInt32}
