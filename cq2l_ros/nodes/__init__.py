"""rclpy nodes: thin adapters between DDS messages and the numpy core.

Nodes run numpy's BLAS single-threaded unless the environment says otherwise: their matrices
are small (16 x 16 for CartPole), and waking BLAS worker threads for each answer costs more
than the product itself (measured: 38 of 20,000 answers lost at 1 kHz with worker threads,
none without). This must happen before numpy is first imported.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
