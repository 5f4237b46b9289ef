"""fvla_drake: ForceVLA2 (force-aware VLA with hybrid force-position control) in Drake."""

__version__ = "0.1.0"

from fvla_drake import cpu_dispatch as _cpu_dispatch

# Before anything imports numpy: its and OpenBLAS's kernels pinned to the AVX2 ones, so the
# simulation's bits do not depend on the CPU kind (fvla_drake.cpu_dispatch).
_cpu_dispatch.pin()
