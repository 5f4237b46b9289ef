"""Per-feature normalisation statistics, in NumPy (computed by the data pipeline or training).

`compute_stats(source)` reads a dict of arrays or any iterable of samples (dicts of arrays or
CPU tensors) and returns, per key, the per-feature mean, std, min, max, q01 and q99 over
every leading axis (for ``action``: over samples and chunk steps, padded steps excluded).
`affine_params(stats, mode)` turns one entry into the (center, scale) of
x_norm = (x - center) / scale:

- ``zscore``: center = mean, scale = std (openpi's pi0);
- ``quantile``: [q01, q99] -> [-1, 1]: center = (q01 + q99) / 2, scale = (q99 - q01) / 2
  (openpi's pi0.5);
- ``scale``: center = 0, scale = FORCE_SCALE (the paper's 100 N / 15 Nm, for wrenches);
- ``identity``.

A feature whose spread is below ``min_spread`` (a constant, e.g. the w of a delta quaternion
that never rotates) is only shifted: its scale is 1, so noise is not blown up.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from fvla_drake.config import FORCE_SCALE
from fvla_drake.policy.configuration import PolicyConfig
from fvla_drake.policy.labels import MEASURED_FORCE_CHUNK_KEY, acp_targets_from_actions

STATS_FORMAT_VERSION = 1
STATE_KEY = "observation.state"
FORCE_KEY = "observation.force"
ACTION_KEY = "action"
ACTION_PAD_KEY = "action_is_pad"
ACP_TARGET_KEY = "acp_target"
"""Derived key: the ACP labels of the actions (`labels.acp_targets_from_actions`)."""
STATS_KEYS: tuple[str, ...] = (STATE_KEY, FORCE_KEY, ACTION_KEY)
STAT_NAMES: tuple[str, ...] = ("mean", "std", "min", "max", "q01", "q99")
QUANTILES = (0.01, 0.99)
"""The quantiles of the ``quantile`` mode (openpi: q01 / q99)."""

Stats = dict[str, dict[str, Any]]
"""key -> {"mean": [D], "std": [D], "min", "max", "q01", "q99": [D], "count": int}."""


def _rows(value: Any, key: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim == 0:
        raise ValueError(f"stats: {key!r} must have a feature axis, got a scalar")
    return arr.reshape(-1, arr.shape[-1])


def _valid_action_rows(action: Any, pad: Any | None) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    rows = a.reshape(-1, a.shape[-1])
    if pad is None:
        return rows
    keep = ~np.asarray(pad, dtype=bool).reshape(-1)
    if keep.shape[0] != rows.shape[0]:
        raise ValueError(f"stats: action_is_pad {np.shape(pad)} does not match action {a.shape}")
    return rows[keep]


def summarize(rows: np.ndarray) -> dict[str, Any]:
    """Per-feature statistics of [N, D] rows."""
    if rows.ndim != 2 or rows.shape[0] == 0:
        raise ValueError(f"stats: need a non-empty [N, D] array, got shape {rows.shape}")
    if not np.all(np.isfinite(rows)):
        raise ValueError("stats: data contain NaN or inf")
    q01, q99 = np.quantile(rows, QUANTILES, axis=0)
    return {
        "mean": rows.mean(0).tolist(),
        "std": rows.std(0).tolist(),
        "min": rows.min(0).tolist(),
        "max": rows.max(0).tolist(),
        "q01": q01.tolist(),
        "q99": q99.tolist(),
        "count": int(rows.shape[0]),
    }


def compute_stats(
    source: Mapping[str, Any] | Iterable[Mapping[str, Any]],
    keys: Iterable[str] = STATS_KEYS,
    max_items: int | None = None,
    config: PolicyConfig | None = None,
) -> Stats:
    """Normalisation statistics of a dataset.

    Args:
        source: a dict key -> array [N, ..., D] (all rows at once), or an iterable of samples
            (a torch Dataset, a list of dicts) whose values are arrays / CPU tensors [..., D].
            ``action_is_pad`` (same leading shape as ``action`` without D), if present,
            removes padded steps from the action statistics.
        keys: which keys to summarise; missing keys are skipped.
        max_items: read at most this many samples of an iterable source.
        config: gives ACP's label parameters; when ``action`` is summarised, the derived
            ``acp_target`` statistics are added too (defaults of PolicyConfig if None).

    Returns:
        key -> per-feature statistics (see `Stats`).
    """
    keys = tuple(keys)
    cfg = config or PolicyConfig()
    collected: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    measured: list[np.ndarray] = []       # the wrench measured along the chunks: ACP's labels
    if isinstance(source, Mapping):
        for key in keys:
            if key not in source:
                continue
            if key == ACTION_KEY:
                collected[key].append(_valid_action_rows(source[key], source.get(ACTION_PAD_KEY)))
                if MEASURED_FORCE_CHUNK_KEY in source:
                    measured.append(_valid_action_rows(source[MEASURED_FORCE_CHUNK_KEY], source.get(ACTION_PAD_KEY)))
            else:
                collected[key].append(_rows(source[key], key))
    else:
        for i, item in enumerate(source):
            if max_items is not None and i >= max_items:
                break
            if not isinstance(item, Mapping):
                raise TypeError(f"stats: sample {i} is a {type(item).__name__}, expected a mapping")
            for key in keys:
                if key not in item:
                    continue
                if key == ACTION_KEY:
                    collected[key].append(_valid_action_rows(item[key], item.get(ACTION_PAD_KEY)))
                    if MEASURED_FORCE_CHUNK_KEY in item:
                        measured.append(_valid_action_rows(item[MEASURED_FORCE_CHUNK_KEY], item.get(ACTION_PAD_KEY)))
                else:
                    collected[key].append(_rows(item[key], key))
    stats: Stats = {}
    for key, parts in collected.items():
        if parts:
            stats[key] = summarize(np.concatenate(parts, axis=0))
    if ACTION_KEY in collected and collected[ACTION_KEY]:
        actions = np.concatenate(collected[ACTION_KEY], axis=0)
        force = None
        if measured:
            force = np.concatenate(measured, axis=0)
            if len(measured) != len(collected[ACTION_KEY]) or force.shape[0] != actions.shape[0]:
                raise ValueError(f"stats: {MEASURED_FORCE_CHUNK_KEY!r} must come with every action chunk, "
                                 f"got {force.shape[0]} rows for {actions.shape[0]}")
        acp = acp_targets_from_actions(
            actions,
            cfg.acp_k_min,
            cfg.acp_k_max,
            cfg.acp_f_low,
            cfg.acp_f_high,
            measured_force=force,
        )
        stats[ACP_TARGET_KEY] = summarize(acp)
    if not stats:
        raise ValueError(f"stats: none of the keys {keys} found in the source")
    return stats


def affine_params(entry: Mapping[str, Any] | None, mode: str, dim: int, min_spread: float) -> tuple[np.ndarray, np.ndarray]:
    """(center, scale) [dim] of x_norm = (x - center) / scale for one key.

    Args:
        entry: that key's statistics (None when the statistics do not have it).
        mode: ``identity`` | ``zscore`` | ``quantile`` | ``scale``.
        dim: expected feature count.
        min_spread: spreads below this give scale 1 (shift only).

    Raises:
        ValueError: unknown mode, missing statistics for a data-driven mode, or a dimension
            mismatch.
    """
    if mode == "identity":
        return np.zeros(dim), np.ones(dim)
    if mode == "scale":
        if dim != len(FORCE_SCALE):
            raise ValueError(f"mode 'scale' is for wrenches of {len(FORCE_SCALE)} features, got {dim}")
        return np.zeros(dim), np.asarray(FORCE_SCALE, dtype=np.float64)
    if mode not in ("zscore", "quantile"):
        raise ValueError(f"unknown normalisation mode {mode!r}")
    if entry is None:
        raise ValueError(f"mode {mode!r} needs statistics")
    if mode == "zscore":
        center = np.asarray(entry["mean"], np.float64)
        spread = np.asarray(entry["std"], np.float64)
    else:
        lo = np.asarray(entry["q01"], np.float64)
        hi = np.asarray(entry["q99"], np.float64)
        center, spread = 0.5 * (lo + hi), 0.5 * (hi - lo)
    if center.shape != (dim,) or spread.shape != (dim,):
        raise ValueError(f"statistics have {center.shape[0]} features, expected {dim}")
    scale = np.where(spread < min_spread, 1.0, spread)
    return center, scale


def validate_stats(stats: Any) -> Stats:
    """Check the structure of loaded statistics; raise ValueError naming the problem."""
    if not isinstance(stats, dict):
        raise ValueError("statistics must be a JSON object key -> entry")
    for key, entry in stats.items():
        if not isinstance(entry, dict):
            raise ValueError(f"statistics entry {key!r} is not an object")
        lengths = set()
        for name in STAT_NAMES:
            if name not in entry:
                raise ValueError(f"statistics entry {key!r} lacks {name!r}")
            values = entry[name]
            if not isinstance(values, list) or not all(isinstance(v, (int, float)) for v in values):
                raise ValueError(f"statistics {key!r}.{name} must be a list of numbers")
            lengths.add(len(values))
        if len(lengths) != 1:
            raise ValueError(f"statistics entry {key!r} has fields of different lengths {sorted(lengths)}")
    return stats


def save_stats(stats: Stats, path: str | Path) -> None:
    Path(path).write_text(json.dumps({"format_version": STATS_FORMAT_VERSION, "features": stats}, indent=1))


def load_stats(path: str | Path) -> Stats:
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or data.get("format_version") != STATS_FORMAT_VERSION:
        raise ValueError(f"format_version must be {STATS_FORMAT_VERSION}")
    return validate_stats(data.get("features"))
