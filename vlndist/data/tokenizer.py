"""Instruction tokenizer and vocabulary, built from the training instructions and saved as JSON beside
whatever uses them (a run directory, a checkpoint).

Tokens are lower-cased words, numbers and single punctuation marks, as the R2R tokenizer splits on
``\\W+`` and keeps punctuation. Encoded instructions are ``[CLS] w1 ... wn [EOS]``, cut to ``max_length``
(default 80: 0.34% of R2R train instructions are longer), padded with ``[PAD]`` (id 0).
"""

from __future__ import annotations

import json
import re
from collections import Counter
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .errors import DataError
from .paths import atomic_write_bytes

PAD, UNK, CLS, EOS = "[PAD]", "[UNK]", "[CLS]", "[EOS]"
SPECIALS = (PAD, UNK, CLS, EOS)
_TOKEN = re.compile(r"[a-z0-9]+|[^\sa-z0-9]")
FORMAT = "vlndist-vocab-1"


def tokenize(text: str) -> list[str]:
    return _TOKEN.findall(text.lower())


class Vocabulary:
    def __init__(self, words: Iterable[str], max_length: int = 80, min_count: int = 1):
        words = [w for w in words if w not in SPECIALS]
        self.itos = list(SPECIALS) + words
        self.stoi = {w: i for i, w in enumerate(self.itos)}
        if len(self.stoi) != len(self.itos):
            raise ValueError("vocabulary words must be unique")
        if max_length < 3:
            raise ValueError(f"max_length must be at least 3, got {max_length}")
        self.max_length = int(max_length)
        self.min_count = int(min_count)

    pad_id, unk_id, cls_id, eos_id = 0, 1, 2, 3

    def __len__(self) -> int:
        return len(self.itos)

    @classmethod
    def build(cls, texts: Iterable[str], min_count: int = 1, max_length: int = 80, max_size: int | None = None):
        """Words seen at least ``min_count`` times, most frequent first (ties alphabetical: deterministic)."""
        counts = Counter(t for text in texts for t in tokenize(text))
        ranked = sorted((w for w, c in counts.items() if c >= min_count), key=lambda w: (-counts[w], w))
        if max_size is not None:
            ranked = ranked[: max(0, max_size - len(SPECIALS))]
        return cls(ranked, max_length=max_length, min_count=min_count)

    def encode(self, text: str, max_length: int | None = None) -> tuple[np.ndarray, int]:
        """Token ids (max_length,) int32, padded, and the unpadded length."""
        n = max_length or self.max_length
        ids = [self.cls_id] + [self.stoi.get(t, self.unk_id) for t in tokenize(text)][: n - 2] + [self.eos_id]
        out = np.zeros(n, dtype=np.int32)
        out[: len(ids)] = ids
        return out, len(ids)

    def encode_batch(self, texts: list[str], max_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        pairs = [self.encode(t, max_length) for t in texts]
        return np.stack([p[0] for p in pairs]), np.array([p[1] for p in pairs], dtype=np.int32)

    def decode(self, ids) -> str:
        return " ".join(self.itos[i] for i in ids if i not in (self.pad_id, self.cls_id, self.eos_id))

    def to_json(self) -> dict:
        return {"format": FORMAT, "max_length": self.max_length, "min_count": self.min_count, "words": self.itos}

    def save(self, path: Path) -> None:
        atomic_write_bytes(Path(path), json.dumps(self.to_json(), indent=0).encode())

    @classmethod
    def from_json(cls, data: dict, source: str = "<vocabulary>") -> "Vocabulary":
        if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("words"), list):
            raise DataError(source, f"not a vlndist vocabulary (expected format {FORMAT!r} and a 'words' list)")
        words = data["words"]
        if tuple(words[: len(SPECIALS)]) != SPECIALS:
            raise DataError(source, f"vocabulary must start with the special tokens {SPECIALS}")
        return cls(words[len(SPECIALS):], max_length=int(data.get("max_length", 80)), min_count=int(data.get("min_count", 1)))

    @classmethod
    def load(cls, path: Path) -> "Vocabulary":
        try:
            data = json.loads(Path(path).read_bytes())
        except (OSError, json.JSONDecodeError) as e:
            raise DataError(path, f"cannot read vocabulary: {e}") from None
        return cls.from_json(data, str(path))
