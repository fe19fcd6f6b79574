"""Hashed instruction embeddings: an offline stand-in for the Cosmos-Reason1 cache (toy world, tests).

Each lower-cased word maps to a fixed random unit vector (seeded by a stable hash of the word) plus a
sinusoidal code of its position, so word identity and order ("red ball ... blue box" vs "blue ball ... red
box") are both visible. Any instruction has rows, unseen ones included (``text.kind="hashed"``).
"""

from __future__ import annotations

import hashlib
import math
import re
from collections.abc import Sequence

import numpy as np

from agra_jax.config.errors import ConfigError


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
            raise ConfigError(f"instruction {text!r} has {len(words)} words > text.max_tokens={max_tokens}")
        for pos, word in enumerate(words):
            table[n, pos] = _word_vector(word, dim) + 0.5 * _position_code(pos, dim)
    return table
