"""The dataset's `observation.environment_state` layout: one width for every task.

Each task names the fields of its privileged world state (`Task.environment_state_names`: object
poses as `gear.x` .. `gear.qz`, targets, `dirt.markers_left`, ...). The dataset stores the union
of the names of *all* registered tasks (registry order, each name once), whatever tasks a run
records, so every v2 dataset has the same columns and LeRobot's `merge_datasets` can join them;
a frame holds its own task's values and 0 in the other fields. `meta/info.json` lists per task
the names that apply (`fvla_environment_state_tasks`). docs/dataset.md has the table.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Sequence

import numpy as np


@lru_cache(maxsize=None)
def environment_state_layout(task_names: tuple[str, ...] | None = None
                             ) -> tuple[tuple[str, ...], tuple[tuple[str, tuple[str, ...]], ...]]:
    """(union of the names, ((task, its names), ...)) over `task_names` (default: every task)."""
    from fvla_drake.tasks import TASK_NAMES, get_task

    union: list[str] = []
    per_task = []
    for name in (TASK_NAMES if task_names is None else task_names):
        fields = tuple(get_task(name).environment_state_names)
        if len(set(fields)) != len(fields):
            raise ValueError(f"task {name}: environment_state_names has duplicates: {fields}")
        per_task.append((name, fields))
        union.extend(f for f in fields if f not in union)
    return tuple(union), tuple(per_task)


def scatter(values: np.ndarray, fields: Sequence[str], union: Sequence[str]) -> np.ndarray:
    """[T, len(union)] float32: `values` [T, len(fields)] in their union columns, 0 elsewhere."""
    values = np.asarray(values, dtype=np.float64)
    index = {n: i for i, n in enumerate(union)}
    missing = [f for f in fields if f not in index]
    if missing:
        raise ValueError(f"environment state fields {missing} are not in the dataset's names")
    if values.ndim != 2 or values.shape[1] != len(fields):
        raise ValueError(f"environment state: expected [T, {len(fields)}] values, got {list(values.shape)}")
    out = np.zeros((values.shape[0], len(union)), dtype=np.float64)
    out[:, [index[f] for f in fields]] = values
    return out.astype(np.float32)
