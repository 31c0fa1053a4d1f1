"""``python -m cq2l_ros.study ARGS``: ``cq2l reproduce ARGS``."""

import sys

from cq2l_ros.study.command import main

if __name__ == "__main__":
    sys.exit(main())
