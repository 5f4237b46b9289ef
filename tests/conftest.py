import os

# Tests run on 2 cores next to other work: keep torch and BLAS to one thread each.
os.environ.setdefault("OMP_NUM_THREADS", "1")

# Before any test module imports numpy: numpy's and OpenBLAS's kernels pinned (fvla_drake.cpu_dispatch).
import fvla_drake  # noqa: E402,F401
