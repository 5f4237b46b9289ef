"""python -m fvla_drake.scenarios.clean_board: one trial of clean_board (see fvla_drake/tasks/clean_board.py)."""

import sys

from fvla_drake.scenarios.common import main

if __name__ == "__main__":
    sys.exit(main("clean_board"))
