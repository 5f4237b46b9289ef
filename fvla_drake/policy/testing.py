"""Synthetic batches of the data contract, for tests, benchmarks and smoke runs.

`synthetic_batch(config, batch_size, generator)` returns random tensors with every key that
any variant reads (docs/conventions.md): uint8 views, a plausible state (unit quaternion,
gripper inside its stroke), wrench and wrench history, prompts from `SYNTHETIC_PROMPTS`, a
chunk of relative actions with unit delta quaternions, no padding, and a transition label.
"""

from __future__ import annotations

import torch

from fvla_drake.config import GRIPPER_MAX_OPENING_M
from fvla_drake.policy.configuration import PolicyConfig, tiny_config
from fvla_drake.policy.modeling import build_policy
from fvla_drake.policy.normalize import compute_stats

SYNTHETIC_TASKS: tuple[str, ...] = (
    "wipe the whiteboard with the sponge",
    "press the bottle down until it clicks",
)
SYNTHETIC_FORCE_PROMPTS: tuple[str, ...] = (
    "approach the board",
    "press down on the board with 10 N and wipe from left to right",
)
SYNTHETIC_PROMPTS: tuple[str, ...] = SYNTHETIC_TASKS + SYNTHETIC_FORCE_PROMPTS
"""Every prompt a synthetic batch uses: build the tokenizer from these."""
FORCE_STD_N = 5.0
"""Std of the synthetic wrench, N (and Nm)."""
POSITION_STEP_STD_M = 0.02
"""Std of the synthetic relative positions, m."""


def _unit_quaternions(shape: tuple[int, ...], spread: float, generator: torch.Generator) -> torch.Tensor:
    q = torch.cat([torch.ones(*shape, 1), spread * torch.randn(*shape, 3, generator=generator)], dim=-1)
    return q / q.norm(dim=-1, keepdim=True)


def synthetic_batch(config: PolicyConfig, batch_size: int, generator: torch.Generator) -> dict:
    """A random batch with every key of the data contract (see module docstring)."""
    s, b, h = config.image_size, batch_size, config.chunk_size
    batch: dict = {
        f"observation.images.{cam}": torch.randint(0, 256, (b, 3, s, s), dtype=torch.uint8, generator=generator)
        for cam in config.camera_names
    }
    state = torch.cat(
        [
            0.3 * torch.randn(b, 3, generator=generator),
            _unit_quaternions((b,), 0.3, generator),
            GRIPPER_MAX_OPENING_M * torch.rand(b, 1, generator=generator),
        ],
        dim=-1,
    )
    batch["observation.state"] = state
    batch["observation.force"] = FORCE_STD_N * torch.randn(b, config.force_dim, generator=generator)
    batch["observation.force_history"] = FORCE_STD_N * torch.randn(
        b, config.force_history_len, config.force_dim, generator=generator
    )
    batch["task"] = [SYNTHETIC_TASKS[i % len(SYNTHETIC_TASKS)] for i in range(b)]
    batch["force_prompt"] = [SYNTHETIC_FORCE_PROMPTS[i % len(SYNTHETIC_FORCE_PROMPTS)] for i in range(b)]
    batch["action"] = torch.cat(
        [
            POSITION_STEP_STD_M * torch.randn(b, h, 3, generator=generator),
            _unit_quaternions((b, h), 0.05, generator),
            FORCE_STD_N * torch.randn(b, h, config.force_dim, generator=generator),
            GRIPPER_MAX_OPENING_M * torch.rand(b, h, 1, generator=generator),
        ],
        dim=-1,
    )
    batch["action_is_pad"] = torch.zeros(b, h, dtype=torch.bool)
    batch["transition"] = torch.rand(b, generator=generator)
    batch["observation.prompt_time"] = 8.0 * torch.rand(b, generator=generator)
    # the wrench measured along the chunk (ACP's labels): the commanded one plus sensor-like noise
    batch["measured_force_chunk"] = batch["action"][..., 7:13] + 0.5 * torch.randn(b, h, config.force_dim, generator=generator)
    return batch


def save_tiny_checkpoint(directory, variant: str = "forcevla2", seed: int = 0):
    """An untrained `tiny_config` policy with statistics of a synthetic batch, saved to `directory`
    (for tests of tools that load checkpoints); returns the path."""
    torch.manual_seed(seed)
    cfg = tiny_config(variant)
    data = synthetic_batch(cfg, 16, torch.Generator().manual_seed(seed))
    stats = compute_stats({k: v.numpy() for k, v in data.items() if isinstance(v, torch.Tensor)})
    return build_policy(cfg, list(SYNTHETIC_PROMPTS), stats=stats).eval().save_pretrained(directory)


def save_front_end(out, config: PolicyConfig, seed: int = 123):
    """A front end of `config`'s encoder (its read-out, channels, stem and width) with the
    weights of a freshly built policy (torch seed `seed`), written as `fvla_drake.policy.pretrain`
    writes one: OUT/front_end.safetensors and OUT/front_end.json. Returns OUT."""
    import json
    from pathlib import Path

    from safetensors.torch import save_file

    from fvla_drake.policy.pretrain import FRONT_END_DOC, FRONT_END_WEIGHTS
    out = Path(out)
    torch.manual_seed(seed)
    donor = build_policy(config, ["x"]).model.vision
    out.mkdir(parents=True)
    save_file({f"vision.{k}": v.contiguous() for k, v in donor.state_dict().items()}, str(out / FRONT_END_WEIGHTS))
    doc = {"vision_channels": list(config.vision_channels), "vision_stem_patch": config.vision_stem_patch,
           "vlm_width": config.vlm_width}
    if config.vision_readout == "keypoints":
        doc.update(vision_readout="keypoints", vision_keypoints=config.vision_keypoints)
    (out / FRONT_END_DOC).write_text(json.dumps(doc))
    return out
