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

This module is the file format and knows no model class. `save_pretrained(policy, dir)` writes
any object with ``config``, ``tokenizer``, ``stats`` and ``state_dict()`` into a temporary
sibling directory (`fvla_drake.utils.atomic.temporary_path`) and moves it into place with
os.replace, so a reader never sees a half-written checkpoint (an existing checkpoint is first
moved aside, then deleted); its files get the process's default mode (0644 under the usual
umask). `read_checkpoint(dir)` checks every file and returns what a policy is built from;
`load_state(module, contents)` checks the weights against the module and loads them.
`PretrainedPolicy` puts both behind ``save_pretrained`` / ``from_pretrained`` on a model class
(`fvla_drake.policy.modeling.ForceVLA2Policy`, whose module also defines `load_pretrained`), so
modeling imports this module and never the other way round.

Every problem raises `CheckpointError` (a ValueError) that names the file and the problem:
missing file, malformed JSON, an unknown top-level key, unknown format version, wrong variant, a
config that contradicts the variant table, vocabulary size, missing / unexpected / mis-shaped
weights, weights that are not finite (NaN or inf, naming the tensor).
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open
from safetensors.torch import save as safetensors_bytes

from fvla_drake.policy.configuration import (
    ADDED_FIELDS,
    FORMER_PATHWAYS,
    CONFIG_FORMAT_VERSION,
    VARIANTS,
    PolicyConfig,
    variant_pathway,
)
from fvla_drake.policy.normalize import Stats, load_stats, save_stats
from fvla_drake.policy.tokenizer import WordTokenizer
from fvla_drake.utils.atomic import TMP_SUFFIX, temporary_path, write_file_synced

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
STATS_FILE = "normalization.json"
TOKENIZER_FILE = "tokenizer.json"
CHECKPOINT_FILES: tuple[str, ...] = (CONFIG_FILE, WEIGHTS_FILE, STATS_FILE, TOKENIZER_FILE)
LIBRARY = "fvla_drake.policy"
SAVE_DTYPES = {torch.float32: "float32", torch.float16: "float16"}
CONFIG_KEYS: tuple[str, ...] = ("format_version", "library", "variant", "config")
"""The top-level keys of config.json (all written by `save_pretrained`; any other is refused)."""


class CheckpointError(ValueError):
    """A checkpoint directory that cannot be loaded; the message names the file and why."""


def publish_directory(tmp: Path, final: Path) -> None:
    """Moves a finished directory into place atomically (an existing one is moved aside, then
    deleted), so a reader never sees a half-written checkpoint."""
    if final.exists():
        old = final.parent / f".{final.name}.old-{uuid.uuid4().hex[:8]}{TMP_SUFFIX}"
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def canonical_safetensors(data: bytes) -> bytes:
    """The same safetensors file with its JSON header's keys sorted, so that the same weights and
    metadata always give the same bytes (`safetensors.torch.save` writes the `__metadata__` map in
    an arbitrary order). The data section and every tensor's offsets are unchanged; the header is
    padded with spaces to a multiple of 8 bytes, as the format asks.
    """
    n = int.from_bytes(data[:8], "little")
    header = json.loads(data[8:8 + n].decode("utf-8"))
    if isinstance(header.get("__metadata__"), dict):
        header["__metadata__"] = dict(sorted(header["__metadata__"].items()))
    text = json.dumps(dict(sorted(header.items())), separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % 8)
    return len(text).to_bytes(8, "little") + text + data[8 + n:]


def save_pretrained(policy: Any, directory: str | Path, dtype: torch.dtype = torch.float32) -> Path:
    """Write `policy` to `directory` (created or replaced atomically).

    Args:
        policy: the policy to save: any object with ``config`` (a PolicyConfig), ``tokenizer``
            (a WordTokenizer), ``stats`` and ``state_dict()`` (a ForceVLA2Policy).
        directory: target directory.
        dtype: torch.float32 (default) or torch.float16 (half the size; loads back as float32).

    Returns:
        The directory's path.
    """
    if dtype not in SAVE_DTYPES:
        raise ValueError(f"dtype must be one of {list(SAVE_DTYPES)}, got {dtype}")
    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_path(directory)
    tmp.mkdir()
    try:
        cfg = policy.config
        config_doc = {
            "format_version": CONFIG_FORMAT_VERSION,
            "library": LIBRARY,
            "variant": cfg.variant,
            "config": cfg.to_dict(),
        }
        write_file_synced(tmp / CONFIG_FILE, json.dumps(config_doc, indent=1).encode())
        tensors = {
            name: (t.detach().to(dtype) if t.is_floating_point() else t.detach()).contiguous().cpu()
            for name, t in policy.state_dict().items()
        }
        metadata = {"format_version": str(CONFIG_FORMAT_VERSION), "variant": cfg.variant, "dtype": SAVE_DTYPES[dtype]}
        # (bytes, then a file of the default mode: safetensors' save_file makes it 0600)
        write_file_synced(tmp / WEIGHTS_FILE, canonical_safetensors(safetensors_bytes(tensors, metadata=metadata)))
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
    unknown = sorted(set(doc) - set(CONFIG_KEYS))
    if unknown:
        raise CheckpointError(f"{path}: unknown top-level key(s) {unknown}; known: {list(CONFIG_KEYS)} "
                              "(settings of the policy belong in 'config')")
    if doc.get("format_version") != CONFIG_FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format_version {doc.get('format_version')!r}, this code reads {CONFIG_FORMAT_VERSION}"
        )
    if doc.get("library", LIBRARY) != LIBRARY:
        raise CheckpointError(f"{path}: library {doc.get('library')!r}, this code reads {LIBRARY!r} checkpoints")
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
    differ = {k: (v, expected[k]) for k, v in cfg.pathway().items()
              if v != expected[k] and k not in older and v not in FORMER_PATHWAYS.get((name, k), ())}
    if differ:
        detail = ", ".join(f"{k}={v[0]!r} (table: {v[1]!r})" for k, v in differ.items())
        raise CheckpointError(f"{path}: config contradicts the variant table for {name!r}: {detail}")
    return cfg


@dataclass
class CheckpointContents:
    """What a checkpoint directory holds, checked file by file (`read_checkpoint`)."""

    directory: Path
    config: PolicyConfig
    tokenizer: WordTokenizer
    stats: Stats
    tensors: dict[str, torch.Tensor] = field(repr=False)
    metadata: dict[str, str] = field(default_factory=dict)


def read_checkpoint(directory: str | Path, variant: str | None = None) -> CheckpointContents:
    """Read and check every file of a checkpoint directory written by `save_pretrained`.

    Args:
        directory: the checkpoint directory.
        variant: if given, the checkpoint must be of this variant.

    Raises:
        CheckpointError: naming the file and the problem (the weights' names and shapes are
            checked against a model by `load_state`).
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
        if isinstance(e, CheckpointError):
            raise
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
    bad = [name for name, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        t = tensors[bad[0]]
        detail = f"{int(torch.isnan(t).sum())} NaN, {int(torch.isinf(t).sum())} inf of {t.numel()} values"
        raise CheckpointError(f"{weights_path}: {len(bad)} tensor(s) hold non-finite weights, e.g. {bad[0]!r} "
                              f"({detail}); the training diverged or the file was damaged: use an earlier "
                              "checkpoint")
    return CheckpointContents(directory, cfg, tokenizer, stats, tensors, dict(metadata))


def load_state(module: torch.nn.Module, contents: CheckpointContents) -> None:
    """Load the checkpoint's weights into `module` (built from ``contents.config``), as float32.

    Raises:
        CheckpointError: missing, unexpected or mis-shaped tensors.
    """
    weights_path = contents.directory / WEIGHTS_FILE
    tensors = contents.tensors
    expected = module.state_dict()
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
        raise CheckpointError(f"{weights_path}: weights do not match {CONFIG_FILE} ({contents.config.variant}): "
                              + " | ".join(problems))
    converted = {k: (t.to(torch.float32) if t.is_floating_point() else t) for k, t in tensors.items()}
    module.load_state_dict(converted, strict=True)


class PretrainedPolicy:
    """``save_pretrained`` / ``from_pretrained`` for a policy class (a mixin beside nn.Module).

    The class is built as ``cls(config, tokenizer, stats)`` and holds ``config``, ``tokenizer``,
    ``stats`` and ``state_dict()`` (LeRobot's PreTrainedPolicy, for this checkpoint layout).
    """

    def save_pretrained(self, directory: str | Path, dtype: torch.dtype = torch.float32) -> Path:
        """Write the checkpoint directory atomically (`save_pretrained`)."""
        return save_pretrained(self, directory, dtype=dtype)

    @classmethod
    def from_pretrained(cls, directory: str | Path, variant: str | None = None,
                        map_location: str | torch.device = "cpu"):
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
        contents = read_checkpoint(directory, variant)
        try:
            policy = cls(contents.config, contents.tokenizer, contents.stats)
        except ValueError as e:
            raise CheckpointError(f"{contents.directory}: cannot build the policy: {e}") from None
        load_state(policy, contents)
        return policy.to(map_location).eval()
