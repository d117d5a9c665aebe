"""Tokenizer-free language input: a word vocabulary built from the task instructions.

Words are lowercased and punctuation is split off (``"Press red, then blue."`` ->
``press red , then blue .``). Id 0 pads, id 1 is every word not in the
vocabulary. The policy embeds each word and its position, so "red then blue"
and "blue then red" differ token by token. Saved with the checkpoint as a JSON
list of words (index = id).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Iterable

import torch

PAD, UNK = "<pad>", "<unk>"
_WORD = re.compile(r"\w+|[^\w\s]")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower())


class Vocabulary:
    def __init__(self, tokens: Iterable[str]):
        tokens = list(tokens)
        if tokens[:2] != [PAD, UNK]:
            raise ValueError(f"a vocabulary starts with {[PAD, UNK]}, got {tokens[:2]}")
        if len(set(tokens)) != len(tokens):
            raise ValueError("vocabulary has duplicate words")
        self.tokens = tokens
        self.index = {w: i for i, w in enumerate(tokens)}

    @classmethod
    def from_instructions(cls, instructions: Iterable[str]) -> "Vocabulary":
        found = sorted({w for text in instructions for w in words(text)})
        return cls([PAD, UNK, *found])

    def __len__(self) -> int:
        return len(self.tokens)

    def __eq__(self, other) -> bool:
        return isinstance(other, Vocabulary) and self.tokens == other.tokens

    def encode(self, text: str) -> list[int]:
        unk = self.index[UNK]
        return [self.index.get(w, unk) for w in words(text)]

    def encode_batch(self, texts: Iterable[str], max_words: int) -> torch.Tensor:
        """[B, max_words] long ids, 0-padded; longer instructions are cut at max_words."""
        texts = list(texts)
        out = torch.zeros(len(texts), max_words, dtype=torch.long)
        for row, text in enumerate(texts):
            ids = self.encode(text)[:max_words]
            out[row, :len(ids)] = torch.tensor(ids, dtype=torch.long)
        return out

    def decode(self, ids: Iterable[int]) -> str:
        return " ".join(self.tokens[i] for i in ids if i != 0)

    def to_json(self) -> str:
        return json.dumps(self.tokens)

    @classmethod
    def from_json(cls, text: str) -> "Vocabulary":
        tokens = json.loads(text)
        if not isinstance(tokens, list) or not all(isinstance(t, str) for t in tokens):
            raise ValueError("a vocabulary file holds a JSON list of strings")
        return cls(tokens)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Vocabulary":
        try:
            return cls.from_json(Path(path).read_text())
        except ValueError as err:
            raise ValueError(f"{path}: {err}") from err
