"""A frozen word-table text encoder for small trained models.

The released models embed the instruction with umT5-XXL (5.7 B parameters). Models
trained on this machine use a fixed table instead: every word of the instruction
maps to a seeded Gaussian vector (drawn from the word's bytes and the seed, so one
word has one vector in every instruction), tokens in word order, zero padding past
the last word, the mask True on real tokens. Nothing in it is learned: like the
released text encoder it is frozen, and instructions that share words share tokens.
The embeddings are written in the documented precomputed-embeddings format
(:func:`copper_probe.models.text_encoder.save_text_embeddings`) beside the checkpoint,
where extraction finds them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from copper_probe.errors import UserInputError
from copper_probe.models.pretrained import TEXT_EMBEDDINGS_FILE
from copper_probe.models.text_encoder import save_text_embeddings

__all__ = ["TEXT_EMBEDDINGS_FILE", "word_table_embeddings", "write_word_table"]
ENCODER_NAME = "word-table"


def word_vector(word: str, dim: int, seed: int) -> np.ndarray:
    """The fixed float32 [dim] vector of one (lower-cased) word, norm about 1."""
    entropy = [int(seed), *word.lower().encode("utf-8")]
    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    return (rng.standard_normal(dim) / np.sqrt(dim)).astype(np.float32)


def word_table_embeddings(
    instructions: Sequence[str], length: int, dim: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Embeddings [n, length, dim] float32 and mask [n, length] bool of ``instructions``.

    Raises:
        UserInputError: an instruction has no words or more words than ``length``.
    """
    rows, masks = [], []
    for text in instructions:
        words = text.split()
        if not words:
            raise UserInputError("word-table text encoder: got an empty instruction; every episode needs a task")
        if len(words) > length:
            raise UserInputError(
                f"word-table text encoder: instruction {text!r} has {len(words)} words, the model takes "
                f"{length} tokens; shorten it or build the model with a larger text_max_tokens"
            )
        emb = np.zeros((length, dim), dtype=np.float32)
        emb[: len(words)] = np.stack([word_vector(w, dim, seed) for w in words])
        rows.append(torch.from_numpy(emb))
        masks.append(torch.arange(length) < len(words))
    return torch.stack(rows), torch.stack(masks)


def write_word_table(path: str | Path, instructions: Sequence[str], length: int, dim: int, seed: int = 0) -> Path:
    """Write the word-table embeddings of ``instructions`` as a precomputed-embeddings file."""

    emb, mask = word_table_embeddings(instructions, length, dim, seed)
    return save_text_embeddings(path, list(instructions), emb, mask, encoder=f"{ENCODER_NAME} (seed {seed})")
