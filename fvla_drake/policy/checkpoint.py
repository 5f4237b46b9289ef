"""Checkpoint directories (the Hugging Face / LeRobot layout) with validated loading.

A checkpoint is a directory holding

=====================  =====================================================================
file                   content
=====================  =====================================================================
config.json            {"format_version", "library", "variant", "config": PolicyConfig}
model.safetensors      the weights (float32, or float16 with ``dtype=torch.float16``);
                       metadata: format_version, variant, dtype
normalization.json     {"format_version", "features": key -> per-feature statistics}
tokenizer.json         the word-level vocabulary
=====================  =====================================================================

`save_pretrained` writes into a temporary sibling directory and moves it into place with
os.replace, so a reader never sees a half-written checkpoint (an existing checkpoint is
first moved aside, then deleted). `load_pretrained` checks every file and raises
`CheckpointError` (a ValueError) that names the file and the problem: missing file,
malformed JSON, unknown format version, wrong variant, a config that contradicts the
variant table, vocabulary size, missing / unexpected / mis-shaped weights.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save_file

from fvla_drake.policy.configuration import (
    ADDED_FIELDS,
    CONFIG_FORMAT_VERSION,
    VARIANTS,
    PolicyConfig,
    variant_pathway,
)
from fvla_drake.policy.modeling import ForceVLA2Policy
from fvla_drake.policy.normalize import load_stats, save_stats
from fvla_drake.policy.tokenizer import WordTokenizer

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "normalization.json"
TOKENIZER_FILE = "tokenizer.json"
CHECKPOINT_FILES: tuple[str, ...] = (CONFIG_FILE, WEIGHTS_FILE, STATS_FILE, TOKENIZER_FILE)
LIBRARY = "fvla_drake.policy"
SAVE_DTYPES = {torch.float32: "float32", torch.float16: "float16"}


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be loaded; the message names the file and why."""


def publish_directory(tmp: Path, final: Path) -> None:
    """Moves a finished directory into place atomically (an existing one is moved aside, then
    deleted), so a reader never sees a half-written checkpoint."""
    if final.exists():
        old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def save_pretrained(policy: ForceVLA2Policy, directory: str | Path, dtype: torch.dtype = torch.float32) -> Path:
    """Write `policy` to `directory` (created or replaced atomically).

    Args:
        policy: the policy to save.
        directory: target directory.
        dtype: torch.float32 (default) or torch.float16 (half the size; loads back as float32).

    Returns:
        The directory's path.
    """
    if dtype not in SAVE_DTYPES:
        raise ValueError(f"dtype must be one of {list(SAVE_DTYPES)}, got {dtype}")
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = directory.parent / f".{directory.name}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        cfg = policy.config
        config_doc = {
            "format_version": CONFIG_FORMAT_VERSION,
            "library": LIBRARY,
            "variant": cfg.variant,
            "config": cfg.to_dict(),
        }
        (tmp / CONFIG_FILE).write_text(json.dumps(config_doc, indent=1))
        tensors = {
            name: (t.detach().to(dtype) if t.is_floating_point() else t.detach()).contiguous().cpu()
            for name, t in policy.state_dict().items()
        }
        metadata = {"format_version": str(CONFIG_FORMAT_VERSION), "variant": cfg.variant, "dtype": SAVE_DTYPES[dtype]}
        save_file(tensors, str(tmp / WEIGHTS_FILE), metadata=metadata)
        save_stats(policy.stats, tmp / STATS_FILE)
        policy.tokenizer.save(tmp / TOKENIZER_FILE)
        publish_directory(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: malformed JSON ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: cannot read ({e})") from None


def read_config(directory: str | Path, variant: str | None = None) -> PolicyConfig:
    """The validated PolicyConfig of a checkpoint directory (no weights are read)."""
    directory = Path(directory)
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise CheckpointError(f"{directory}: missing file {CONFIG_FILE}")
    doc = _read_json(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("config"), dict):
        raise CheckpointError(f"{path}: expected an object with a 'config' object")
    if doc.get("format_version") != CONFIG_FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format_version {doc.get('format_version')!r}, this code reads {CONFIG_FORMAT_VERSION}"
        )
    name = doc.get("variant")
    if name not in VARIANTS:
        raise CheckpointError(f"{path}: unknown variant {name!r}; known: {sorted(VARIANTS)}")
    if doc["config"].get("variant") != name:
        raise CheckpointError(f"{path}: 'variant' is {name!r} but config.variant is {doc['config'].get('variant')!r}")
    if variant is not None and name != variant:
        raise CheckpointError(f"{path}: checkpoint is variant {name!r}, expected {variant!r}")
    try:
        cfg = PolicyConfig.from_dict(doc["config"])
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: invalid config: {e}") from None
    expected = variant_pathway(name)
    # a pathway field added after the checkpoint was written holds what it was trained with
    older = set(ADDED_FIELDS) - set(doc["config"])
    differ = {k: (v, expected[k]) for k, v in cfg.pathway().items() if v != expected[k] and k not in older}
    if differ:
        detail = ", ".join(f"{k}={v[0]!r} (table: {v[1]!r})" for k, v in differ.items())
        raise CheckpointError(f"{path}: config contradicts the variant table for {name!r}: {detail}")
    return cfg


def load_pretrained(directory: str | Path, variant: str | None = None, map_location: str | torch.device = "cpu") -> ForceVLA2Policy:
    """Load a checkpoint directory written by `save_pretrained`.

    Args:
        directory: the checkpoint directory.
        variant: if given, the checkpoint must be of this variant.
        map_location: device of the returned policy.

    Returns:
        The policy in eval mode, float32.

    Raises:
        CheckpointError: naming the file and the problem.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a checkpoint directory")
    missing = [f for f in CHECKPOINT_FILES if not (directory / f).is_file()]
    if missing:
        raise CheckpointError(f"{directory}: missing file(s) {', '.join(missing)}")
    cfg = read_config(directory, variant)

    tok_path = directory / TOKENIZER_FILE
    try:
        tokenizer = WordTokenizer.from_dict(_read_json(tok_path))
    except ValueError as e:
        raise CheckpointError(f"{tok_path}: {e}") from None
    if tokenizer.vocab_size != cfg.vocab_size:
        raise CheckpointError(
            f"{tok_path}: {tokenizer.vocab_size} tokens but {CONFIG_FILE} says vocab_size={cfg.vocab_size}"
        )
    stats_path = directory / STATS_FILE
    try:
        stats = load_stats(stats_path)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{stats_path}: malformed JSON ({e})") from None
    except ValueError as e:
        raise CheckpointError(f"{stats_path}: {e}") from None
    try:
        policy = ForceVLA2Policy(cfg, tokenizer, stats)
    except ValueError as e:
        raise CheckpointError(f"{directory}: cannot build the policy: {e}") from None

    weights_path = directory / WEIGHTS_FILE
    try:
        with safe_open(str(weights_path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {name: f.get_tensor(name) for name in f.keys()}
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{weights_path}: cannot read the weights ({type(e).__name__}: {e})") from None
    if metadata.get("variant") not in (None, cfg.variant):
        raise CheckpointError(
            f"{weights_path}: weights are of variant {metadata.get('variant')!r} but {CONFIG_FILE} says {cfg.variant!r}"
        )
    expected = policy.state_dict()
    problems = []
    absent = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if absent:
        problems.append(f"missing {len(absent)} tensor(s) e.g. {absent[:3]}")
    if extra:
        problems.append(f"unexpected {len(extra)} tensor(s) e.g. {extra[:3]}")
    shapes = [
        f"{k}: file {tuple(tensors[k].shape)} vs config {tuple(v.shape)}"
        for k, v in expected.items()
        if k in tensors and tuple(tensors[k].shape) != tuple(v.shape)
    ]
    if shapes:
        problems.append(f"{len(shapes)} shape mismatch(es): " + "; ".join(shapes[:3]))
    if problems:
        raise CheckpointError(f"{weights_path}: weights do not match {CONFIG_FILE} ({cfg.variant}): " + " | ".join(problems))
    converted = {k: (t.to(torch.float32) if t.is_floating_point() else t) for k, t in tensors.items()}
    policy.load_state_dict(converted, strict=True)
    return policy.to(map_location).eval()
