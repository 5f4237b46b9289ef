"""The ForceVLA2 policy (paper section 3) with its baselines and ablations, in PyTorch.

Layout (LeRobot's configuration / modeling / processor split):

- `configuration`: `PolicyConfig`, the variant table `VARIANTS`, `make_config` (no torch);
- `labels`: the transition label s_hat_t, Theta, ACP's labels and commands (NumPy only);
- `normalize`: normalisation statistics (NumPy only);
- `tokenizer`: the offline word-level tokenizer (no torch);
- `processor`: normalisation + tokenisation of a batch (torch);
- `layers`, `modeling`: the network and `ForceVLA2Policy` (torch);
- `checkpoint`: the checkpoint format: `save_pretrained`, `read_checkpoint`, `CheckpointError`,
  and `PretrainedPolicy` (``save_pretrained`` / ``from_pretrained`` of `ForceVLA2Policy`);
  `modeling.load_pretrained` loads one (modeling imports checkpoint, never the reverse).

The torch-side names are imported lazily, so ``from fvla_drake.policy.labels import
transition_label`` works in a data pipeline without importing torch. Nothing here imports
pydrake.
"""

from __future__ import annotations

import importlib
from typing import Any

from fvla_drake.policy.configuration import (
    DEFAULT_VARIANT,
    VARIANTS,
    PolicyConfig,
    make_config,
    tiny_config,
    variant_table_markdown,
)
from fvla_drake.policy.labels import (
    acp_command,
    acp_labels_from_batch,
    acp_stiffness_label,
    acp_targets_from_actions,
    chunk_to_absolute,
    orientation_alignment,
    transition_label,
    transition_label_from_poses,
)
from fvla_drake.policy.normalize import compute_stats
from fvla_drake.policy.tokenizer import WordTokenizer

_LAZY = {
    "ForceVLA2Policy": "fvla_drake.policy.modeling",
    "FlowMatchingVLA": "fvla_drake.policy.modeling",
    "build_policy": "fvla_drake.policy.modeling",
    "PolicyProcessor": "fvla_drake.policy.processor",
    "CheckpointError": "fvla_drake.policy.checkpoint",
    "save_pretrained": "fvla_drake.policy.checkpoint",
    "load_pretrained": "fvla_drake.policy.modeling",
}

__all__ = [
    "DEFAULT_VARIANT",
    "VARIANTS",
    "PolicyConfig",
    "make_config",
    "tiny_config",
    "variant_table_markdown",
    "acp_command",
    "acp_labels_from_batch",
    "acp_stiffness_label",
    "acp_targets_from_actions",
    "chunk_to_absolute",
    "orientation_alignment",
    "transition_label",
    "transition_label_from_poses",
    "compute_stats",
    "WordTokenizer",
    *_LAZY,
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'fvla_drake.policy' has no attribute {name!r}")
