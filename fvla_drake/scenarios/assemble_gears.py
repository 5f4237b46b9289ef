"""python -m fvla_drake.scenarios.assemble_gears: one trial of assemble_gears (see fvla_drake/tasks/assemble_gears.py)."""

import sys

from fvla_drake.scenarios.common import main

if __name__ == "__main__":
    sys.exit(main("assemble_gears"))
