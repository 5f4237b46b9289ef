"""Console-script entry points that must act before torch is imported."""

from __future__ import annotations

import sys


def train() -> int:
    """``fvla-train``: `fvla_drake.train.main`, with MKL's kernels chosen first
    (`fvla_drake.mkl_dispatch`, as ``python -m fvla_drake.train`` does)."""
    from fvla_drake import mkl_dispatch
    mkl_dispatch.enable_for_command(sys.argv[1:])
    from fvla_drake.train import main
    return main()
