"""OUT/loss.csv (one row per logged window of steps) and its plot OUT/loss.png."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fvla_drake.training.errors import TrainingError
from fvla_drake.utils.atomic import atomic_write_bytes, atomic_write_text


class LossLog:
    """OUT/loss.csv: one row per logged window; the header is fixed by the first row.

    On resume, rows after the resumed step (written after the checkpoint by a run that then
    died) are dropped, and so is a row torn by a kill in the middle of its write, so the file
    describes exactly one trajectory. The file is rewritten atomically; a row is appended with
    one write.
    """

    def __init__(self, path: Path, resume_step: int | None):
        self.path = path
        self.fields: list[str] | None = None
        self._rows: list[dict[str, str]] = []
        if resume_step is not None and path.exists():
            with open(path, newline="") as f:
                reader = csv.DictReader(f)
                self.fields = list(reader.fieldnames or []) or None
                self._rows = [r for r in reader if _whole(r, self.fields) and int(r["step"]) <= resume_step]
            self._rewrite()
        elif path.exists():
            path.unlink()

    def _rewrite(self) -> None:
        if self.fields is None:
            return
        buf = io.StringIO(newline="")
        w = csv.DictWriter(buf, fieldnames=self.fields)
        w.writeheader()
        w.writerows(self._rows)
        atomic_write_text(self.path, buf.getvalue())

    def write(self, row: Mapping[str, float]) -> None:
        if self.fields is None:
            self.fields = list(row)
            self._rewrite()
        extra = [k for k in row if k not in self.fields]
        if extra:
            raise TrainingError(f"{self.path}: new columns {extra} (the file was written by another variant?)")
        buf = io.StringIO(newline="")
        csv.DictWriter(buf, fieldnames=self.fields).writerow({k: _fmt_csv(row.get(k, "")) for k in self.fields})
        data = buf.getvalue().encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
        try:
            os.write(fd, data)
        finally:
            os.close(fd)


def _whole(row: Mapping[str, Any], fields: list[str] | None) -> bool:
    """Whether a parsed loss.csv row has every column and an integer step (not torn)."""
    if fields is None or None in row or any(row.get(k) is None for k in fields):
        return False
    try:
        int(row["step"])
        float(row[fields[-1]])
    except (TypeError, ValueError, KeyError):
        return False
    return True


def _fmt_csv(value: Any) -> str:
    if isinstance(value, float):
        return repr(value)
    return str(value)


def plot_loss(csv_path: Path, png_path: Path) -> Path | None:
    """Loss curves, learning rate and gradient norm of loss.csv as a PNG (matplotlib, Agg)."""
    if not csv_path.exists():
        return None
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return None
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    steps = np.array([int(r["step"]) for r in rows])
    col = lambda k: np.array([float(r[k]) for r in rows])  # noqa: E731
    loss_keys = [k for k in rows[0] if k == "loss" or k.endswith("_loss")]
    fig = Figure(figsize=(11, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax_loss, ax_lr, ax_grad = fig.subplots(1, 3)
    for k in loss_keys:
        y = col(k)
        if np.all(y > 0):
            ax_loss.plot(steps, y, label=k, lw=1.2 if k == "loss" else 0.8)
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.set_title("training loss (normalised units)")
    ax_loss.legend(fontsize=8)
    ax_loss.grid(alpha=0.3)
    ax_lr.plot(steps, col("lr"))
    ax_lr.set_xlabel("step")
    ax_lr.set_title("learning rate")
    ax_lr.grid(alpha=0.3)
    ax_grad.plot(steps, col("grad_norm"))
    ax_grad.set_xlabel("step")
    ax_grad.set_title("gradient norm (before clipping)")
    ax_grad.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(png_path, buf.getvalue())
    return png_path
