# The gym bridge's simulated MountainCar robot (gym_bridge_node, interface: robot, env_id
# MountainCar-v0, command_type std_msgs/msg/Float64MultiArray) as a robot mapping (format:
# cq2l_ros/robot/mapping.py): a robot that reports its reward and its episode ends on topics of
# their own. The nodes' parameters are in robot_mountaincar_params.yaml beside this file.
observation:
  inputs:
    - topic: joint_states
      type: sensor_msgs/msg/JointState
      # position, velocity: MountainCar-v0's observation, in its order and units
      fields: [position.car, velocity.car]
  max_age: 0.1            # seconds; an older observation gets the safe command
command:
  topic: cmd
  type: std_msgs/msg/Float64MultiArray
  actions:                # MountainCar-v0's actions 0, 1, 2
    - {data: [-1.0]}      # action 0: push left
    - {data: [0.0]}       # action 1: no push
    - {data: [1.0]}       # action 2: push right
  tolerance: 0.5          # a logged command within 0.5 of an entry is that action; farther is dropped
  safe: {data: [0.0]}     # no push
  # What the robot applied: the push it reports as the car's effort (-1, 0 or +1); the action
  # labels of a log come from it (else from the cmd topic under zero-order hold).
  applied: {topic: joint_states, type: sensor_msgs/msg/JointState, field: effort.car}
# MountainCar-v0: -1 per step, reported by the robot with each step
reward: {topic: reward, type: std_msgs/msg/Float32}
# True on an episode's last step. The robot publishes the state it ends in (final_state:
# published); an end at the 200th step is the time limit (a truncation), any other the goal.
episode: {topic: episode_end, type: std_msgs/msg/Bool, max_steps: 200}
