"""Dataset layer: the in-memory Episode, the LeRobot v3.0 writer and reader, the image
augmentations and the dataset statistics of the paper's appendix B. See docs/dataset.md.

The reader and the augmentations import torch; the writer side (Episode, LeRobotV3Writer) does
not, so generation workers stay light. Names are loaded on first use.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Episode": "fvla_drake.data.episode",
    "DatasetError": "fvla_drake.data.lerobot_v3",
    "DatasetSpec": "fvla_drake.data.lerobot_v3",
    "LeRobotV3Writer": "fvla_drake.data.lerobot_v3",
    "episode_index_for": "fvla_drake.data.lerobot_v3",
    "image_key": "fvla_drake.data.lerobot_v3",
    "VideoConfig": "fvla_drake.data.video",
    "LeRobotV3Dataset": "fvla_drake.data.reader",
    "reexpress_action_chunk": "fvla_drake.data.reader",
    "collate_samples": "fvla_drake.data.reader",
    "ImageAugmentation": "fvla_drake.data.augment",
    "augment_images": "fvla_drake.data.augment",
    "StateShift": "fvla_drake.data.augment",
    "Transforms": "fvla_drake.data.augment",
    "segment_skills": "fvla_drake.data.stats",
    "compute_statistics": "fvla_drake.data.stats",
    "quat_canonical": "fvla_drake.data.quaternion",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'fvla_drake.data' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)


def __dir__() -> list[str]:
    return __all__
