"""python -m fvla_drake.scenarios.clean_vase: one trial of clean_vase (see fvla_drake/tasks/clean_vase.py)."""

import sys

from fvla_drake.scenarios.common import main

if __name__ == "__main__":
    sys.exit(main("clean_vase"))
