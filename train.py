"""Train safe SAC on the UR5 moving-obstacle task: ``python train.py --help`` lists every flag."""

import sys

from mjx_safe_sac.train_cli import main

if __name__ == "__main__":
    sys.exit(main())
