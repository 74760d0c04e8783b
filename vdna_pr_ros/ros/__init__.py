"""ROS 2 side: the node, message conversion, parameters, bag replay, the node launcher."""

import os

# The node searches one query at a time beside a busy backbone thread: idle OpenMP threads
# (faiss) must sleep, not spin on the core the backbone needs. Set before faiss loads; an
# explicit setting in the environment wins.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')
