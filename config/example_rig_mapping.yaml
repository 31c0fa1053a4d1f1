# A robot mapping for a cart-pole driver that knows nothing of this package (test/rig_driver.py):
# the mapping a user writes from the driver's documentation alone (format: cq2l_ros/robot/mapping.py).
# The driver publishes its state as sensor_msgs/JointState (joints trolley and swing) stamped at
# each tick, holds the last std_msgs/Float64 force (newtons) it received until the next one,
# publishes a Float32 score and a Bool "finished" with every step, ends an episode at a failure
# or at its 200th step, and then resets without publishing the state it failed in.
observation:
  inputs:
    - topic: /rig/state
      type: sensor_msgs/msg/JointState
      fields: [position.trolley, velocity.trolley, position.swing, velocity.swing]
  max_age: 0.1            # seconds (5 ticks at 50 Hz); an older observation gets the safe command
command:
  topic: /rig/force
  type: std_msgs/msg/Float64
  actions: [{data: -10.0}, {data: 10.0}]   # action 0: push left 10 N, action 1: push right
  safe: {data: 0.0}                         # no push
reward: {topic: /rig/score, type: std_msgs/msg/Float32}
# true on the episode's last step; the failed state is never published; the 200th step is the time limit
episode: {topic: /rig/finished, type: std_msgs/msg/Bool, final_state: omitted, max_steps: 200}
