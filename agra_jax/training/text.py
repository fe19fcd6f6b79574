"""Instruction embeddings as a device-resident table indexed by ``instruction_id``.

Batches carry int ids, never embeddings: the step gathers ``table[instruction_id] -> [B, L, D]``
on device. The table is frozen and sharded along its feature axis with the same logical name
(``text_in``) as the first Cosmos projection, so the lookup and the projection stay local.

Two sources: ``cache`` (Cosmos-Reason1 embeddings written by ``python -m agra_jax.data.embed_text``)
and ``hashed``: an offline stand-in for the toy world and tests, where each lower-cased word maps to a
fixed random unit vector (seeded by a stable hash of the word) plus a sinusoidal code of its position, so
word identity and order ("red ball ... blue box" vs "blue ball ... red box") are both visible.
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Sequence

import numpy as np


def _word_vector(word: str, dim: int) -> np.ndarray:
    seed = int.from_bytes(hashlib.sha256(word.encode()).digest()[:8], "little")
    v = np.random.default_rng(seed).standard_normal(dim)
    return v / np.linalg.norm(v)


def _position_code(pos: int, dim: int) -> np.ndarray:
    i = np.arange(dim // 2)
    angles = pos / (10000.0 ** (2 * i / dim))
    code = np.zeros(dim)
    code[0::2][: len(i)] = np.sin(angles)
    code[1::2][: len(i)] = np.cos(angles)
    return code / math.sqrt(dim / 2)


def hashed_text_table(instructions: Sequence[str], max_tokens: int, dim: int) -> np.ndarray:
    """``[len(instructions), max_tokens, dim]`` float32; padding tokens are zero."""
    table = np.zeros((len(instructions), max_tokens, dim), np.float32)
    for n, text in enumerate(instructions):
        words = re.findall(r"[a-z0-9]+", text.lower())
        if len(words) > max_tokens:
            raise ValueError(f"instruction {text!r} has {len(words)} words > text.max_tokens={max_tokens}")
        for pos, word in enumerate(words):
            table[n, pos] = _word_vector(word, dim) + 0.5 * _position_code(pos, dim)
    return table


def load_text_table(text_cfg, instructions: Sequence[str]) -> np.ndarray:
    """The table for ``instructions`` (index = instruction id) from ``text_cfg.kind``."""
    if text_cfg.kind == "hashed":
        return hashed_text_table(instructions, text_cfg.max_tokens, text_cfg.dim)
    if text_cfg.kind == "cache":
        from agra_jax.data.text import load_text_cache

        table = load_text_cache(text_cfg.path, instructions)
        if table.shape[1:] != (text_cfg.max_tokens, text_cfg.dim):
            raise ValueError(
                f"text cache {text_cfg.path}: embeddings {table.shape[1:]} != (text.max_tokens, text.dim) = "
                f"{(text_cfg.max_tokens, text_cfg.dim)}"
            )
        return table
    raise ValueError(f"text.kind={text_cfg.kind!r}: use 'cache' or 'hashed'")
