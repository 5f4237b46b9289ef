"""MKL's matrix products on AMD CPUs: chosen by the CPU's instruction sets, not its vendor.

torch's CPU wheels link Intel's oneMKL for float32 matrix products (``BLAS_INFO=mkl``). MKL picks
its kernels by asking ``mkl_serv_intel_cpu_true()`` first: on a CPU whose vendor is not Intel the
answer is no, and MKL runs a generic code path whatever the CPU can do. Measured on an AMD EPYC of
family 26 model 2 (Zen 5: AVX-512), 2 threads, the training step's product shapes
([1792 x 128] by [128 x 384] and its transposes): 98-126 GFLOP/s on MKL's own choice, 222-346
GFLOP/s with the vendor question answered by the CPU's features (MKL then runs the AVX-512 kernels
it runs on an Intel Xeon); docs/performance.md has the training step's figures.

`enable` loads, before torch is imported, a two-line shared library that defines
``mkl_serv_intel_cpu_true`` to return 1, with ``RTLD_GLOBAL``: torch's library resolves MKL's call
to it, and MKL selects its kernels by CPUID's feature bits, as on an Intel CPU with the same
instruction sets. The library is compiled once with the machine's C compiler (``$CC``, ``cc`` or
``gcc``) into the user's cache folder; without a compiler, or with torch imported already (too late
for this process), MKL keeps its own choice and `enable` says why.

Where it is used: the training command (``python -m fvla_drake.train`` and ``fvla-train``, and so
every training of ``fvla_drake.experiments``) and the learner's speed benchmarks. Not in
evaluation, data generation or the closed loop: a policy's inference keeps the arithmetic its
committed evaluations were made with (docs/reproducibility.md). Choice: ``auto`` (the default:
on x86-64 CPUs with AVX2 and FMA whose vendor is not Intel) or ``library`` (MKL's own choice),
from the command's ``--mkl-dispatch`` or the ``FVLA_MKL_DISPATCH`` variable. On Intel CPUs the two
are the same kernels. The products' results differ from MKL's generic path in the last bits, so a
run records which path it trained with (`status`), and its resume says where that changed.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

from fvla_drake.cpu_dispatch import cpu_flags, cpu_info

logger = logging.getLogger("fvla_drake.mkl_dispatch")

CHOICES: tuple[str, ...] = ("auto", "library")
"""``--mkl-dispatch`` / ``FVLA_MKL_DISPATCH`` values."""
VARIABLE = "FVLA_MKL_DISPATCH"
OPTION = "--mkl-dispatch"
SHIM_SYMBOL = "mkl_serv_intel_cpu_true"
SHIM_SOURCE = (
    "/* fvla_drake.mkl_dispatch: MKL's vendor question answered by the CPU's features, so that it\n"
    "   chooses its kernels by CPUID's instruction-set bits on every x86-64 CPU. */\n"
    f"int {SHIM_SYMBOL}(void) {{ return 1; }}\n"
)

CPU_FEATURES = "cpu-features"
"""`status`: MKL chooses its kernels by the CPU's instruction sets (an Intel CPU, or the shim loaded)."""
VENDOR_GENERIC = "vendor-generic"
"""`status`: MKL's generic path for a CPU whose vendor is not Intel."""
NOT_MKL = "not-mkl"
"""`status`: not an x86-64 CPU, or torch's BLAS is not MKL."""

_loaded: ctypes.CDLL | None = None
_why_not: str | None = None


def choice_from(argv: Sequence[str], environ: dict[str, str] | None = None) -> str:
    """The requested choice: ``--mkl-dispatch X`` / ``--mkl-dispatch=X`` in `argv`, else the
    ``FVLA_MKL_DISPATCH`` variable, else ``auto``. A value that is not a choice is returned as
    given (the command's argument parser names it)."""
    environ = os.environ if environ is None else environ
    args = list(argv)
    for i, arg in enumerate(args):
        if arg == OPTION and i + 1 < len(args):
            return args[i + 1]
        if arg.startswith(OPTION + "="):
            return arg.split("=", 1)[1]
    return environ.get(VARIABLE, "auto").strip() or "auto"


def intel_cpu() -> bool:
    return cpu_info().get("vendor_id") == "GenuineIntel"


def applies_here() -> bool:
    """Whether ``auto`` loads the shim on this machine: Linux on x86-64 with AVX2 and FMA, a CPU
    vendor other than Intel (on Intel MKL's choice is by features already)."""
    return (sys.platform.startswith("linux") and platform.machine().lower() in ("x86_64", "amd64")
            and {"avx2", "fma"} <= cpu_flags() and not intel_cpu())


def cache_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "fvla_drake"


def compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc"):
        if name and shutil.which(name):
            return name
    return None


def build_shim(folder: Path | None = None) -> Path:
    """The shim's shared library, compiled once per source (its hash names the file) and published
    atomically. Raises OSError (no compiler, or the compiler failed) with the reason."""
    digest = hashlib.sha256(SHIM_SOURCE.encode()).hexdigest()[:12]
    folder = cache_dir() if folder is None else folder
    target = folder / f"mkl_cpu_features-{digest}.so"
    if target.exists():
        return target
    cc = compiler()
    if cc is None:
        raise OSError("no C compiler found ($CC, cc or gcc)")
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        src = Path(tmp) / "shim.c"
        src.write_text(SHIM_SOURCE)
        out = Path(tmp) / "shim.so"
        proc = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(out), str(src)],
                              capture_output=True, text=True)
        if proc.returncode != 0 or not out.exists():
            raise OSError(f"{cc} failed: {proc.stderr.strip()[:300]}")
        os.replace(out, target)
    return target


def enable(choice: str = "auto") -> str:
    """Load the shim when `choice` asks for it on this machine (``auto``: `applies_here`); returns
    `status`. Call it before torch is imported; afterwards it changes nothing and `status` says
    why. Never raises for the machine's reasons (no compiler, a read-only cache): MKL then keeps
    its own choice and the reason is logged."""
    global _loaded, _why_not
    if choice not in CHOICES:
        raise ValueError(f"{OPTION} {choice!r}: choose one of {', '.join(CHOICES)} (or set {VARIABLE})")
    if _loaded is not None or choice == "library" or not applies_here():
        return status()
    if "torch" in sys.modules:
        _why_not = "torch was imported before fvla_drake.mkl_dispatch.enable (too late for this process)"
        return status()
    try:
        path = build_shim()
    except OSError as exc:
        try:
            path = build_shim(Path(tempfile.gettempdir()) / f"fvla_drake-{os.getuid()}")
        except OSError:
            _why_not = f"the shim could not be built: {exc}"
            logger.warning("MKL keeps its generic path for this CPU (%s); training runs slower", _why_not)
            return status()
    _loaded = ctypes.CDLL(str(path), mode=os.RTLD_GLOBAL)
    return status()


def enable_for_command(argv: Sequence[str]) -> str:
    """`enable` with the command line's (or the environment's) choice; a value that is not a choice
    changes nothing here (the command's argument parser then names it)."""
    choice = choice_from(argv)
    return enable(choice) if choice in CHOICES else status()


def shim_loaded() -> bool:
    return _loaded is not None


def status() -> str:
    """Which kernels MKL chooses in this process: `CPU_FEATURES`, `VENDOR_GENERIC` or `NOT_MKL`.
    Reads torch's build only where torch is imported already (never imports it)."""
    if not (platform.machine().lower() in ("x86_64", "amd64")):
        return NOT_MKL
    torch = sys.modules.get("torch")
    if torch is not None and not torch.backends.mkl.is_available():
        return NOT_MKL
    if intel_cpu():
        return CPU_FEATURES
    if _loaded is None:
        return VENDOR_GENERIC
    # the symbol MKL's call resolves to is the shim's (first in the global scope)
    mine = ctypes.cast(getattr(_loaded, SHIM_SYMBOL), ctypes.c_void_p).value
    found = ctypes.cast(getattr(ctypes.CDLL(None), SHIM_SYMBOL), ctypes.c_void_p).value
    return CPU_FEATURES if mine == found else VENDOR_GENERIC


def why_not() -> str | None:
    """Why `enable` left MKL's own choice where it was asked not to (None: it was not)."""
    return _why_not


def check_products() -> None:
    """A float32 matrix product of the training step's kind against float64, after torch is
    imported: raises RuntimeError if MKL's kernels on this CPU compute wrongly (a safeguard for
    the shim; never seen)."""
    import torch
    g = torch.Generator().manual_seed(0)
    a = torch.randn(96, 128, generator=g)
    b = torch.randn(128, 384, generator=g)
    err = ((a @ b).double() - a.double() @ b.double()).abs().max().item()
    if not err < 1e-3:
        raise RuntimeError(f"float32 matrix products are wrong on this CPU (max error {err:.3g}) with MKL's "
                           f"kernels chosen by {status()}; rerun with {OPTION} library (or {VARIABLE}=library)")
