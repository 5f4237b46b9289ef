"""An offline word-level tokenizer over the closed vocabulary of the dataset's prompts.

The task and force prompts of our tasks are a few dozen distinct sentences; a word-level
vocabulary built from them covers every prompt exactly, needs no download and is saved with
the checkpoint as ``tokenizer.json``. Unknown words map to ``[UNK]``. Words are lower-cased
runs of letters and digits (a decimal number such as ``12.5`` stays one word); every other
non-space character is a word of its own.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

TOKENIZER_FORMAT_VERSION = 1
PAD, UNK, SEP = "[PAD]", "[UNK]", "[SEP]"
SPECIAL_TOKENS: tuple[str, ...] = (PAD, UNK, SEP)
"""Ids 0, 1, 2 in every vocabulary."""
WORD_PATTERN = r"[a-z0-9]+(?:\.[0-9]+)?|[^\sa-z0-9]"


def state_bin_token(index: int) -> str:
    """The token of pi0.5's state bin `index` (written into the prompt)."""
    return f"<state_{index}>"


class WordTokenizer:
    """Word -> id map with [PAD] = 0, [UNK] = 1, [SEP] = 2.

    Build one with `WordTokenizer.build(prompts)`; save / load with `save` / `load` (JSON).
    """

    def __init__(self, vocab: Sequence[str], pattern: str = WORD_PATTERN):
        vocab = list(vocab)
        if tuple(vocab[: len(SPECIAL_TOKENS)]) != SPECIAL_TOKENS:
            raise ValueError(f"vocabulary must start with {SPECIAL_TOKENS}")
        if len(set(vocab)) != len(vocab):
            raise ValueError("vocabulary has duplicate entries")
        self.vocab: list[str] = vocab
        self.pattern = pattern
        self._regex = re.compile(pattern)
        self._ids = {w: i for i, w in enumerate(vocab)}

    # --- construction -------------------------------------------------------------------
    @classmethod
    def build(cls, prompts: Iterable[str], extra_tokens: Iterable[str] = (), state_bins: int = 0) -> "WordTokenizer":
        """Vocabulary = specials + the sorted words of `prompts` + extra tokens + state bins.

        Args:
            prompts: every task and force prompt of the dataset.
            extra_tokens: any further tokens to reserve.
            state_bins: number of pi0.5 state-bin tokens ``<state_k>`` to add (0 for none);
                `build_policy` adds them only for variants that write the state into the
                prompt.
        """
        words: set[str] = set()
        regex = re.compile(WORD_PATTERN)
        for prompt in prompts:
            words.update(regex.findall(str(prompt).lower()))
        extra = [t for t in extra_tokens if t not in words and t not in SPECIAL_TOKENS]
        bins = [state_bin_token(i) for i in range(state_bins)]
        vocab = list(SPECIAL_TOKENS) + sorted(words) + extra + [b for b in bins if b not in words]
        return cls(vocab)

    # --- use ----------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return len(self.vocab)

    @property
    def pad_id(self) -> int:
        return 0

    @property
    def unk_id(self) -> int:
        return 1

    @property
    def sep_id(self) -> int:
        return 2

    def words(self, text: str) -> list[str]:
        return self._regex.findall(str(text).lower())

    def encode(self, text: str) -> list[int]:
        """Ids of the words of `text` (no padding, no specials)."""
        return [self._ids.get(w, self.unk_id) for w in self.words(text)]

    def token_id(self, token: str) -> int:
        if token not in self._ids:
            raise KeyError(f"token {token!r} is not in the vocabulary")
        return self._ids[token]

    def decode(self, ids: Iterable[int]) -> str:
        return " ".join(self.vocab[i] for i in ids if i != self.pad_id)

    # --- persistence --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format_version": TOKENIZER_FORMAT_VERSION,
            "type": "word_level",
            "lowercase": True,
            "pattern": self.pattern,
            "vocab": self.vocab,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "WordTokenizer":
        if not isinstance(data, dict):
            raise ValueError("tokenizer data must be a JSON object")
        if data.get("format_version") != TOKENIZER_FORMAT_VERSION:
            raise ValueError(
                f"tokenizer format_version {data.get('format_version')!r}, expected {TOKENIZER_FORMAT_VERSION}"
            )
        if data.get("type") != "word_level" or not isinstance(data.get("vocab"), list):
            raise ValueError("tokenizer must be of type 'word_level' with a 'vocab' list")
        return cls(data["vocab"], data.get("pattern", WORD_PATTERN))

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=1))

    @classmethod
    def load(cls, path: str | Path) -> "WordTokenizer":
        return cls.from_dict(json.loads(Path(path).read_text()))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, WordTokenizer) and other.vocab == self.vocab and other.pattern == self.pattern

    def __repr__(self) -> str:
        return f"WordTokenizer(vocab_size={self.vocab_size})"
