rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    cq2l_ros: '{"behavior": "dqn", "behavior_config": {"alpha": 0.0, "batch_size":
      32, "double_q": false, "encoding": "linear", "env_id": "CartPole-v0", "gamma":
      0.99, "huber_delta": 1.0, "learning_rates": {"weights": 0.001}, "mlp_hidden":
      [256, 256], "n_layers": null, "qfunction": "mlp", "seed": 100, "target_update_interval":
      100}, "env_id": "CartPole-v0", "env_seed": 100, "episodes": 1989, "epsilon":
      0.3, "max_return": 200.0, "mean_return": 50.27652086475616, "obs_dim": 4, "seed":
      100, "steps": 100000}'
  duration:
    nanoseconds: 999000000
  files:
  - duration:
      nanoseconds: 999000000
    message_count: 1000
    path: cartpole_dqn.mcap
    starting_time:
      nanoseconds_since_epoch: 1000000
  message_count: 1000
  relative_file_paths:
  - cartpole_dqn.mcap
  ros_distro: rosbags
  starting_time:
    nanoseconds_since_epoch: 1000000
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 1000
    topic_metadata:
      name: /cq2l/transitions
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 4294967295
          sec: 2147483647
        depth: 1000
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 4294967295
          sec: 2147483647
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 4294967295
          sec: 2147483647
        reliability: reliable
      serialization_format: cdr
      type: std_msgs/msg/Float32MultiArray
      type_description_hash: 
        RIHS01_0599f6f85b4bfca379873a0b4375a0aca022156bd2d7021275d116ed1fa8bfe0
  version: 9
