# CartPole-v0: the pipeline's parameters (ros2 run cq2l_ros <node> --ros-args --params-file config/cartpole.yaml)
trainer_node:
  ros__parameters:
    env_id: CartPole-v0
    learner: cq2l            # cq2l | cq2l_d | cq2l_c | vqdqn | cql_mlp | cq2l_single
    alpha: -1.0              # < 0: the learner's default (0.25 for cq2l)
    encoding: linear         # linear RX(lam*s) (the paper's runs) | arctan RX(arctan(lam*s)) (Eq. 5)
    lambda_init: one         # one (the paper) | data (1/std of each input over the dataset)
    seed: 0
    batch_size: 16
    gamma: 0.99
    subscribe: true          # also learn from live cq2l/transitions
    capacity: 1000000
    min_transitions: 1000
    max_updates: 30000          # 0: train until shut down
    publish_every: 1000
    checkpoint_dir: ""       # e.g. /tmp/cq2l_ckpt; "" disables checkpoints
    checkpoint_every: 1000
    resume: false
    lr_schedule: linear      # constant (the paper) | linear decay to 0 at max_updates
    update_slice: 0.002      # seconds of updates per tick while transitions arrive
    idle_update_slice: 0.02  # ... and while the topic is quiet
    diagnostics_period: 1.0

policy_node:
  ros__parameters:
    checkpoint: ""           # a checkpoint file to serve at start; "" waits for the model topic
    subscribe_model: true
    shots: 0                 # > 0: finite-shot readout, as a QPU would report it
    publish_q_values: true
    queue_depth: 0           # observation history: 0 keeps all (every one answered), N keeps the newest N
    seed: 0
    diagnostics_period: 1.0
    warn_throttle: 5.0

gym_bridge_node:
  ros__parameters:
    env_id: CartPole-v0
    episodes: 10
    mode: greedy             # greedy | random | epsilon
    epsilon: 0.1
    timeout: 1.0
    startup_timeout: 60.0
    seed: 0
    publish_transitions: true
    summary_file: ""

bag_recorder_node:
  ros__parameters:
    output: ""               # required: the bag folder to create
    storage: mcap            # mcap | sqlite3
    max_messages: 0
    obs_dim: 0

bag_player_node:
  ros__parameters:
    bag: ""                  # required
    rate: 0.0                # 0: as fast as subscribers take it, without loss
    chunk: 50
    wait_for_subscribers: 1
    ack_timeout: 60.0
