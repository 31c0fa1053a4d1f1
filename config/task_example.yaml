# A task of your own robot: cq2l train BAG --task config/task_example.yaml, or trainer_node
# --ros-args -p task_file:=config/task_example.yaml. Only obs_dim and n_actions are required;
# every other key below shows its derived default (the rules: cq2l_ros/task.py).
name: my_robot
obs_dim: 7                 # observation length: the rows of the bag
n_actions: 5               # discrete actions 0..4
n_qubits: 7                # one per input, at most 8; more inputs than qubits are re-uploaded in groups
n_layers: 5
observables: [[0, 1], [2, 3], [4], [5], [6]]   # 5 consecutive blocks of the 7 qubits, action a reads
                                         # the Z product of block a (or: blocks, ring, as in task.py)
encoding: linear           # RX(lam * s); arctan: RX(arctan(lam * s))
input_scale: data          # 1/(3 std) of each input over the training data, kept in the checkpoint;
                           # none, or one positive number per input
