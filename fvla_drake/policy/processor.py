"""Pre- and post-processing between the data contract and the network (LeRobot's processor).

`PolicyProcessor.prepare_inputs(batch)` turns a batch of the data contract into normalised
network inputs; `prepare_targets(batch)` gives the flow target and its mask;
`postprocess_actions(x)` turns the flow's output back into the contract's action [B, H, 14]
(plus ACP's command features). Image augmentation is NOT here: it belongs to the data reader.

Batch keys (torch tensors, docs/conventions.md):

===============================  ==============  ===========================================
key                              shape           meaning
===============================  ==============  ===========================================
observation.images.{cam}         [B, 3, H, W]    uint8 RGB, or float in [0, 1]
observation.image_features       [B, V, C, G, G] instead of the images, for a frozen conv
                                                 encoder only: its feature maps of the V views
                                                 (`fvla_drake.policy.feature_cache`)
observation.state                [B, 8]          p_WE (m), q_WE (wxyz), gripper opening (m)
observation.force                [B, 6]          contact wrench in S (N, Nm)
observation.force_history        [B, T, 6]       300 Hz wrench samples, oldest first (ACP); the
                                                 dataset's flat [B, T * 6] (t00.fx .. t29.tz) is
                                                 reshaped here
observation.prompt_time          [B]             s since the current force prompt started
task                             list[str]       task prompt
force_prompt                     list[str]       the current subtask's force prompt
action                           [B, H, 14]      targets relative to the chunk's first state
action_is_pad                    [B, H] bool     steps past the episode end
transition                       [B]             s_hat_t in [0, 1]
===============================  ==============  ===========================================

Nothing else reaches the network: in particular `observation.environment_state` (the dataset's
privileged labels) is never read here (`tests/test_policy_system.py` checks it).
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fvla_drake.config import GRIPPER_MAX_OPENING_M
from fvla_drake.policy.configuration import ACP_ACTION_DIM, ACTION_FORCE, PolicyConfig
from fvla_drake.policy.labels import MEASURED_FORCE_CHUNK_KEY, acp_labels_from_batch
from fvla_drake.policy.normalize import (
    ACP_TARGET_KEY,
    ACTION_KEY,
    FORCE_KEY,
    STATE_KEY,
    Stats,
    affine_params,
    validate_stats,
)
from fvla_drake.policy.tokenizer import WordTokenizer, state_bin_token

IMAGE_KEY_PREFIX = "observation.images."
IMAGE_FEATURES_KEY = "observation.image_features"
"""A batch key that stands in for the images of a policy with a frozen conv encoder: the views'
feature maps [B, V, C, G, G] (`fvla_drake.policy.feature_cache`)."""
FORCE_HISTORY_KEY = "observation.force_history"
PROMPT_TIME_KEY = "observation.prompt_time"
TASK_KEY = "task"
FORCE_PROMPT_KEY = "force_prompt"
ACTION_PAD_KEY = "action_is_pad"
TRANSITION_KEY = "transition"


def prompt_time_features(t_p: Tensor, scales_s: tuple[float, ...]) -> Tensor:
    """[B] seconds since the force prompt started -> [B, len(scales_s)] in [-1, 1]:
    2 min(t_p / T, 1) - 1 for each scale T."""
    t_p = torch.as_tensor(t_p)
    if torch.any(~torch.isfinite(t_p)) or torch.any(t_p < 0):
        raise ValueError(f"{PROMPT_TIME_KEY!r} must be finite seconds >= 0")
    scales = torch.tensor(scales_s, dtype=torch.float32, device=t_p.device)
    return 2.0 * torch.clamp(t_p.to(torch.float32)[:, None] / scales, max=1.0) - 1.0


@dataclass
class PolicyInputs:
    """Normalised network inputs of one batch."""

    images: Tensor | None
    """[B, V, 3, S, S] float in [-1, 1]; None when the batch brings `image_features` instead."""
    tokens: Tensor
    """[B, L] long, padded with [PAD] = 0."""
    text_valid: Tensor
    """[B, L] bool, False on padding."""
    state: Tensor
    """[B, state_input_dim] normalised state (with the wrench appended for pi0 w/ F, and the
    prompt-time features for variants with ``prompt_time_input``)."""
    force: Tensor | None
    """[B, 6] normalised wrench, None when the variant has no force input."""
    force_history: Tensor | None
    """[B, vlm_force_tokens, 6] normalised wrench history (ACP), else None."""
    text_all_valid: bool | None = None
    """True when no text token of the batch is padding (the network then builds no attention
    mask); None: read from `text_valid`. Known before the network runs, so that a compiled
    network does not branch on tensor data."""
    image_features: Tensor | None = None
    """[B, V, C, G, G] float: the frozen conv stack's feature maps of the views (a batch's
    `observation.image_features`, `fvla_drake.policy.feature_cache`), in place of `images`."""

    @property
    def batch_size(self) -> int:
        return int((self.images if self.images is not None else self.image_features).shape[0])


def _require(batch: Mapping[str, Any], key: str, why: str) -> Any:
    if key not in batch:
        raise KeyError(f"batch lacks {key!r}, which {why}")
    return batch[key]


def _as_strings(value: Any, batch_size: int, key: str) -> list[str]:
    if isinstance(value, str):
        value = [value]
    value = list(value)
    if len(value) != batch_size:
        raise ValueError(f"{key!r} has {len(value)} entries for a batch of {batch_size}")
    return [str(v) for v in value]


class PolicyProcessor(nn.Module):
    """Normalisation + tokenisation of one policy; the statistics live in non-persistent
    buffers (they are saved as normalization.json, not in the weights)."""

    def __init__(self, config: PolicyConfig, tokenizer: WordTokenizer, stats: Stats | None = None):
        super().__init__()
        self.config = config
        self.tokenizer = tokenizer
        self.stats: Stats = validate_stats(dict(stats or {}))
        cfg = config
        if cfg.state_encoding == "prompt_bins":
            missing = [i for i in (0, cfg.state_bins - 1) if state_bin_token(i) not in tokenizer.vocab]
            if missing:
                raise ValueError(f"variant {cfg.variant!r} needs the {cfg.state_bins} state-bin tokens in the tokenizer")
            self._bin0 = tokenizer.token_id(state_bin_token(0))
            ids = [tokenizer.token_id(state_bin_token(i)) for i in range(cfg.state_bins)]
            if ids != list(range(self._bin0, self._bin0 + cfg.state_bins)):
                raise ValueError("state-bin tokens must have consecutive ids")
        self._register("state", STATE_KEY, cfg.state_norm, cfg.state_dim)
        self._register("force", FORCE_KEY, cfg.force_norm, cfg.force_dim)
        self._register_action()

    # --- normalisation parameters -----------------------------------------------------------
    def _warn_missing(self, key: str, what: str) -> None:
        warnings.warn(f"normalisation statistics have no {key!r}: {what}", stacklevel=3)

    def _register(self, name: str, key: str, mode: str, dim: int) -> None:
        entry = self.stats.get(key)
        if entry is None and mode in ("zscore", "quantile"):
            if key == FORCE_KEY:
                self._warn_missing(key, "the wrench is scaled by FORCE_SCALE")
                mode = "scale"
            else:
                self._warn_missing(key, f"{name} is not normalised")
                mode = "identity"
        center, scale = affine_params(entry, mode, dim, self.config.min_norm_spread)
        self.register_buffer(f"{name}_center", torch.tensor(center, dtype=torch.float32), persistent=False)
        self.register_buffer(f"{name}_scale", torch.tensor(scale, dtype=torch.float32), persistent=False)

    def _register_action(self) -> None:
        cfg = self.config
        mode = cfg.action_norm
        if cfg.action_space == "acp":
            entry = self.stats.get(ACP_TARGET_KEY)
            if entry is not None or mode == "identity":
                center, scale = affine_params(entry, mode, ACP_ACTION_DIM, cfg.min_norm_spread)
            else:
                self._warn_missing(ACP_TARGET_KEY, "ACP targets use fixed scales")
                base = self.stats.get(ACTION_KEY)
                a_c, a_s = (
                    affine_params(base, mode, cfg.action_dim, cfg.min_norm_spread)
                    if base is not None
                    else (np.zeros(cfg.action_dim), np.ones(cfg.action_dim))
                )
                k_mid = 0.5 * (cfg.acp_k_max + cfg.acp_k_min)
                k_half = 0.5 * (cfg.acp_k_max - cfg.acp_k_min)
                center = np.concatenate([a_c[0:7], np.zeros(3), [k_mid], a_c[13:14]])
                scale = np.concatenate([a_s[0:7], np.full(3, cfg.acp_offset_scale), [k_half], a_s[13:14]])
        else:
            entry = self.stats.get(ACTION_KEY)
            if entry is None and mode != "identity":
                self._warn_missing(ACTION_KEY, "the force dims are scaled by FORCE_SCALE, the rest not at all")
                center, scale = np.zeros(cfg.action_dim), np.ones(cfg.action_dim)
                _, force_scale = affine_params(None, "scale", cfg.force_dim, cfg.min_norm_spread)
                scale[ACTION_FORCE] = force_scale
            else:
                center, scale = affine_params(entry, mode, cfg.action_dim, cfg.min_norm_spread)
            idx = list(cfg.action_indices)
            center, scale = center[idx], scale[idx]
        self.register_buffer("action_center", torch.tensor(center, dtype=torch.float32), persistent=False)
        self.register_buffer("action_scale", torch.tensor(scale, dtype=torch.float32), persistent=False)

    @property
    def device(self) -> torch.device:
        return self.action_center.device

    # --- inputs -------------------------------------------------------------------------------
    def _tensor(self, value: Any, key: str, shape_tail: tuple[int, ...]) -> Tensor:
        t = torch.as_tensor(value, device=self.device)
        if tuple(t.shape[1:]) != shape_tail:
            raise ValueError(f"{key!r} must be [{', '.join(['B', *map(str, shape_tail)])}], got {tuple(t.shape)}")
        return t.to(torch.float32)

    def _images(self, batch: Mapping[str, Any]) -> Tensor:
        size = self.config.image_size
        views = []
        for cam in self.config.camera_names:
            key = IMAGE_KEY_PREFIX + cam
            img = torch.as_tensor(_require(batch, key, "every variant needs"), device=self.device)
            if img.ndim != 4 or img.shape[1] != 3:
                raise ValueError(f"{key!r} must be [B, 3, H, W], got {tuple(img.shape)}")
            if img.dtype == torch.uint8:
                img = img.to(torch.float32) / 255.0
            else:
                img = img.to(torch.float32)
                if img.numel() and (float(img.max()) > 1.0 + 1e-3 or float(img.min()) < -1e-3):
                    raise ValueError(f"{key!r}: float images must lie in [0, 1] (uint8 for 0-255)")
            if img.shape[-2:] != (size, size):
                img = F.interpolate(img, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
            views.append(img * 2.0 - 1.0)
        return torch.stack(views, dim=1)

    def _image_features(self, batch: Mapping[str, Any]) -> Tensor:
        """The batch's `observation.image_features` [B, V, C, G, G], checked against the config."""
        cfg = self.config
        if not cfg.vision_frozen:
            raise ValueError(f"{IMAGE_FEATURES_KEY!r} stands in for the images only when the conv encoder "
                             "is frozen (vision_frozen=True); this policy trains it: pass the images")
        feats = torch.as_tensor(batch[IMAGE_FEATURES_KEY], device=self.device)
        want = (len(cfg.camera_names), cfg.vision_channels[-1], cfg.vision_grid, cfg.vision_grid)
        if feats.ndim != 5 or tuple(feats.shape[1:]) != want:
            raise ValueError(f"{IMAGE_FEATURES_KEY!r} must be [B, {', '.join(map(str, want))}] (views "
                             f"{list(cfg.camera_names)}, the conv stack's channels and grid), got {tuple(feats.shape)}")
        return feats.to(torch.float32)

    def normalize_state(self, state: Tensor) -> Tensor:
        return (state - self.state_center) / self.state_scale

    def prompt_time_features(self, t_p: Tensor) -> Tensor:
        """`prompt_time_features` with this config's `prompt_time_scales_s`."""
        return prompt_time_features(t_p, self.config.prompt_time_scales_s)

    def normalize_force(self, force: Tensor) -> Tensor:
        return (force - self.force_center) / self.force_scale

    def _state_bin_ids(self, state_norm: Tensor) -> list[list[int]]:
        n = self.config.state_bins
        bins = torch.floor((state_norm.clamp(-1.0, 1.0) + 1.0) * (n / 2.0)).clamp(0, n - 1).long()
        return (bins + self._bin0).tolist()

    def tokenize(self, tasks: list[str], force_prompts: list[str] | None, state_norm: Tensor | None) -> tuple[Tensor, Tensor]:
        """Token ids [B, L] and validity [B, L] of [task; SEP; force prompt; SEP; state bins].

        Prompts longer than the budget are truncated (force prompt first kept whole, then
        the task cut), with a warning; the state bins are never cut.
        """
        cfg, tok = self.config, self.tokenizer
        length = cfg.max_text_tokens
        bin_ids = self._state_bin_ids(state_norm) if state_norm is not None else None
        rows = []
        for i, task in enumerate(tasks):
            task_ids = tok.encode(task)
            force_ids = tok.encode(force_prompts[i]) if force_prompts is not None else None
            tail: list[int] = []
            if bin_ids is not None:
                tail = [tok.sep_id] + bin_ids[i]
            budget = length - len(tail) - (1 if force_ids is not None else 0)
            if force_ids is not None:
                need = len(task_ids) + len(force_ids)
                if need > budget:
                    warnings.warn(f"prompt of {need} tokens truncated to {budget}", stacklevel=3)
                    force_ids = force_ids[: max(budget - 1, 0)]
                    task_ids = task_ids[: budget - len(force_ids)]
                ids = task_ids + [tok.sep_id] + force_ids + tail
            else:
                if len(task_ids) > budget:
                    warnings.warn(f"prompt of {len(task_ids)} tokens truncated to {budget}", stacklevel=3)
                    task_ids = task_ids[:budget]
                ids = task_ids + tail
            if len(ids) > length:
                raise ValueError(f"max_text_tokens={length} cannot hold the {len(tail)} state tokens")
            rows.append(ids + [tok.pad_id] * (length - len(ids)))
        tokens = torch.tensor(rows, dtype=torch.long, device=self.device)
        return tokens, tokens != tok.pad_id

    def prepare_inputs(self, batch: Mapping[str, Any]) -> PolicyInputs:
        cfg = self.config
        features = self._image_features(batch) if IMAGE_FEATURES_KEY in batch else None
        images = self._images(batch) if features is None else None
        bsz = (images if features is None else features).shape[0]
        state = self._tensor(_require(batch, STATE_KEY, "every variant needs"), STATE_KEY, (cfg.state_dim,))
        state_norm = self.normalize_state(state)
        force_norm = None
        if cfg.uses_force_signal:
            why = f"variant {cfg.variant!r} uses the wrench"
            force_norm = self.normalize_force(self._tensor(_require(batch, FORCE_KEY, why), FORCE_KEY, (cfg.force_dim,)))
        history = None
        if cfg.uses_force_history:
            why = f"variant {cfg.variant!r} reads the wrench history"
            raw = torch.as_tensor(_require(batch, FORCE_HISTORY_KEY, why), device=self.device)
            if raw.ndim == 2 and raw.shape[-1] % cfg.force_dim == 0:   # the dataset's flat storage
                raw = raw.reshape(raw.shape[0], -1, cfg.force_dim)
            if raw.ndim != 3 or raw.shape[-1] != cfg.force_dim or raw.shape[1] < cfg.vlm_force_tokens:
                raise ValueError(
                    f"{FORCE_HISTORY_KEY!r} must be [B, >= {cfg.vlm_force_tokens}, {cfg.force_dim}], got {tuple(raw.shape)}"
                )
            history = self.normalize_force(raw[:, -cfg.vlm_force_tokens :].to(torch.float32))
        tasks = _as_strings(_require(batch, TASK_KEY, "every variant needs"), bsz, TASK_KEY)
        force_prompts = None
        if cfg.use_force_prompt:
            why = f"variant {cfg.variant!r} reads the force prompt"
            force_prompts = _as_strings(_require(batch, FORCE_PROMPT_KEY, why), bsz, FORCE_PROMPT_KEY)
        tokens, valid = self.tokenize(tasks, force_prompts, state_norm if cfg.state_encoding == "prompt_bins" else None)
        state_in = state_norm
        if cfg.force_in_state_vector:
            state_in = torch.cat([state_in, force_norm], dim=-1)
        if cfg.prompt_time_input:
            why = f"variant {cfg.variant!r} reads the time since the force prompt started"
            t_p = self._tensor(_require(batch, PROMPT_TIME_KEY, why), PROMPT_TIME_KEY, ()).reshape(bsz)
            state_in = torch.cat([state_in, self.prompt_time_features(t_p)], dim=-1)
        return PolicyInputs(images, tokens, valid, state_in, force_norm, history, bool(valid.all()), features)

    # --- targets ------------------------------------------------------------------------------
    def prepare_targets(self, batch: Mapping[str, Any]) -> tuple[Tensor, Tensor]:
        """Normalised flow target [B, H, A] and the valid-step mask [B, H]."""
        cfg = self.config
        action = self._tensor(_require(batch, ACTION_KEY, "training needs"), ACTION_KEY, (cfg.chunk_size, cfg.action_dim))
        if cfg.action_space == "acp":
            why = "ACP's labels are the wrench measured at each step of the chunk"
            measured = self._tensor(_require(batch, MEASURED_FORCE_CHUNK_KEY, why), MEASURED_FORCE_CHUNK_KEY,
                                    (cfg.chunk_size, cfg.force_dim))
            target = torch.as_tensor(
                acp_labels_from_batch({ACTION_KEY: action.cpu().numpy(), MEASURED_FORCE_CHUNK_KEY: measured.cpu().numpy()},
                                      cfg), dtype=torch.float32, device=self.device
            )
        else:
            target = action[..., list(cfg.action_indices)]
        target = (target - self.action_center) / self.action_scale
        pad = batch.get(ACTION_PAD_KEY)
        if pad is None:
            valid = torch.ones(target.shape[:2], dtype=torch.bool, device=self.device)
        else:
            valid = ~torch.as_tensor(pad, device=self.device).to(torch.bool)
            if valid.shape != target.shape[:2]:
                raise ValueError(f"{ACTION_PAD_KEY!r} must be [B, {cfg.chunk_size}], got {tuple(valid.shape)}")
        return target, valid

    def transition_target(self, batch: Mapping[str, Any]) -> Tensor:
        why = f"variant {self.config.variant!r} is trained to predict s_t"
        label = torch.as_tensor(_require(batch, TRANSITION_KEY, why), device=self.device).to(torch.float32).reshape(-1)
        if torch.any((label < 0) | (label > 1)):
            raise ValueError(f"{TRANSITION_KEY!r} labels must lie in [0, 1]")
        return label

    # --- outputs ------------------------------------------------------------------------------
    def postprocess_actions(self, x: Tensor) -> dict[str, Tensor]:
        """The flow's normalised output [B, H, A] -> contract action [B, H, 14] (+ ``acp``).

        The delta quaternion is normalised (w >= 0; identity if degenerate), the gripper
        clipped to [0, GRIPPER_MAX_OPENING_M]. Position-only variants return f = 0. ACP
        returns its reference motion as the action (f = 0) and its full prediction
        [B, H, 12] under ``acp`` with the stiffness clipped to [k_min, k_max].
        """
        cfg = self.config
        raw = x * self.action_scale + self.action_center
        bsz, horizon = raw.shape[:2]
        action = torch.zeros(bsz, horizon, cfg.action_dim, dtype=raw.dtype, device=raw.device)
        out: dict[str, Tensor] = {}
        if cfg.action_space == "acp":
            raw = raw.clone()
            raw[..., 10] = raw[..., 10].clamp(cfg.acp_k_min, cfg.acp_k_max)
            raw[..., 11] = raw[..., 11].clamp(0.0, GRIPPER_MAX_OPENING_M)
            action[..., 0:7] = raw[..., 0:7]
            action[..., 13] = raw[..., 11]
        else:
            action[..., list(cfg.action_indices)] = raw
        quat = action[..., 3:7]
        norm = quat.norm(dim=-1, keepdim=True)
        identity = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=raw.dtype, device=raw.device)
        quat = torch.where(norm > 1e-6, quat / norm.clamp_min(1e-6), identity)
        quat = torch.where(quat[..., :1] < 0, -quat, quat)
        action[..., 3:7] = quat
        action[..., 13] = action[..., 13].clamp(0.0, GRIPPER_MAX_OPENING_M)
        if cfg.action_space == "acp":
            raw[..., 3:7] = quat
            out["acp"] = raw
        out["action"] = action
        return out
