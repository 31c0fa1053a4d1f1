# MountainCar-v0: only what differs from the nodes' defaults (every default comes from the code:
# LearnerConfig for the learner's settings; `ros2 param describe` / README list them all).
# ros2 run cq2l_ros <node> --ros-args --params-file config/mountaincar.yaml
trainer_node:
  ros__parameters:
    env_id: MountainCar-v0
    alpha: 4.0            # tuned for this noisy dataset (README)
    lambda_init: data     # 1/std of each input: the velocity stays below 0.07
    max_updates: 60000    # chosen on validation episodes (README, "Learning results"); 0 trains until shut down

gym_bridge_node:
  ros__parameters:
    env_id: MountainCar-v0
