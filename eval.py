"""Evaluate a trained run: ``python eval.py RUN_DIR --help`` lists every flag (see mjx_safe_sac/eval_cli.py and evaluate.py)."""

import sys

from mjx_safe_sac.eval_cli import main

if __name__ == "__main__":
    sys.exit(main())
