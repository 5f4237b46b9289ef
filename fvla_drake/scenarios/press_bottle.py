"""python -m fvla_drake.scenarios.press_bottle: one trial of press_bottle (see fvla_drake/tasks/press_bottle.py)."""

import sys

from fvla_drake.scenarios.common import main

if __name__ == "__main__":
    sys.exit(main("press_bottle"))
