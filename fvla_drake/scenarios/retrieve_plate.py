"""python -m fvla_drake.scenarios.retrieve_plate: one trial of retrieve_plate (see fvla_drake/tasks/retrieve_plate/)."""

import sys

from fvla_drake.scenarios.common import main

if __name__ == "__main__":
    sys.exit(main("retrieve_plate"))
