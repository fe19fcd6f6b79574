"""Instruction embeddings: the Cosmos-Reason1 format, its cache on disk, and the one text-table loader.

Format (diffusers ``Cosmos2_5_PredictBasePipeline._get_prompt_embeds``): chat = system "You are a helpful
assistant who will provide prompts to an image generator." + user prompt, ``add_generation_prompt=False``,
padded/truncated to 512 tokens; Qwen2.5-VL hidden states 1..L (every layer output, not the embeddings),
each normalised over features ``(h - mean) / (std + 1e-8)`` with the unbiased std, concatenated:
``[512, 28 * 3584 = 100352]`` for the 7B model.

Cache on disk (``python -m agra_jax.data.embed_text``): ``DIR/instructions.json`` (the sorted vocabulary,
row order) and ``DIR/embeddings.npy`` ``[V, L, D]`` (float16 by default, memory-mapped on load).

:func:`load_text_table` is the table training, ``load_policy``, eval and the export all read: rows in the
order of the run's instruction ids, from the cache (``text.kind="cache"``) or hashed (``"hashed"``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import numpy as np

from agra_jax.config.errors import ConfigError, MissingInputError
from agra_jax.data.config import DataError
from agra_jax.data.hashed_text import hashed_text_table

SYSTEM_PROMPT = "You are a helpful assistant who will provide prompts to an image generator."
MAX_LENGTH = 512


def tokenize(tokenizer, text: str, max_length: int = MAX_LENGTH) -> list[int]:
    conversation = [
        {"role": "system", "content": [{"type": "text", "text": SYSTEM_PROMPT}]},
        {"role": "user", "content": [{"type": "text", "text": text}]},
    ]
    ids = tokenizer.apply_chat_template(
        conversation,
        tokenize=True,
        add_generation_prompt=False,
        add_vision_id=False,
        max_length=max_length,
        truncation=True,
        padding="max_length",
    )
    ids = ids["input_ids"] if not isinstance(ids, list) and "input_ids" in ids else ids
    return list(ids)


def encode(texts: list[str], model, tokenizer, max_length: int = MAX_LENGTH, batch_size: int = 4) -> np.ndarray:
    """``texts`` -> float32 ``[N, max_length, num_layers * hidden]`` (torch model, no grad)."""
    import torch  # optional dependency: only the embed_text command runs the text encoder

    check_chat_template(tokenizer, type(tokenizer).__name__)

    device = next(model.parameters()).device
    out = []
    for i in range(0, len(texts), batch_size):
        ids = torch.tensor([tokenize(tokenizer, t, max_length) for t in texts[i : i + batch_size]], device=device)
        with torch.no_grad():
            hidden = model(input_ids=ids, output_hidden_states=True).hidden_states
        layers = [(h - h.mean(-1, keepdim=True)) / (h.std(-1, keepdim=True) + 1e-8) for h in hidden[1:]]
        out.append(torch.cat(layers, dim=-1).float().cpu().numpy())
    return np.concatenate(out)


def save_text_cache(cache_dir: str, texts: list[str], embeddings: np.ndarray, dtype: str = "float16") -> None:
    """Write ``DIR/instructions.json`` (``texts``, row order) and ``DIR/embeddings.npy`` ``[V, L, D]``."""
    os.makedirs(cache_dir, exist_ok=True)
    with open(os.path.join(cache_dir, "instructions.json"), "w") as f:
        json.dump(list(texts), f, indent=1)
    np.save(os.path.join(cache_dir, "embeddings.npy"), embeddings.astype(dtype))


CACHE_FILES = ("instructions.json", "embeddings.npy")
EMBED_COMMAND = "python -m agra_jax.data.embed_text --config=<the run's config> --model=<Cosmos-Reason1 dir> --out=DIR"


def check_chat_template(tokenizer, where: str) -> None:
    """The Cosmos text format is a chat: a tokenizer without a chat template cannot produce it."""
    if not getattr(tokenizer, "chat_template", None):
        raise ConfigError(
            f"tokenizer {where} has no chat template: the Cosmos-Reason1 text format needs Qwen2.5-VL's "
            "(pass --tokenizer=<Qwen2.5-VL-7B-Instruct dir>, whose tokenizer_config.json carries it)"
        )


def read_text_cache(cache_dir: str) -> tuple[list[str], np.ndarray]:
    """``(instructions, embeddings [V, L, D] memory-mapped)`` of a cache directory, checked for consistency."""
    missing = [f for f in CACHE_FILES if not os.path.isfile(os.path.join(cache_dir, f))]
    if missing:
        raise DataError(f"text cache {cache_dir} lacks {missing}: write it with `{EMBED_COMMAND}`")
    names = os.path.join(cache_dir, "instructions.json")
    with open(names) as f:
        cached = json.load(f)
    if not isinstance(cached, list) or not all(isinstance(t, str) for t in cached):
        raise DataError(f"{names}: expected a JSON list of instruction strings")
    arr_path = os.path.join(cache_dir, "embeddings.npy")
    table = np.load(arr_path, mmap_mode="r")
    if table.ndim != 3 or table.shape[0] != len(cached):
        raise DataError(f"{arr_path}: shape {table.shape}, expected [{len(cached)} (instructions.json), L, D]")
    return cached, table


def load_text_table(text_cfg, instructions: Sequence[str], *, allow_random: bool = False) -> np.ndarray:
    """``[len(instructions), text.max_tokens, text.dim]``: row ``i`` embeds ``instructions[i]`` (instruction id i).

    ``text_cfg``: the run's ``config.text`` (``kind``, ``path``, ``max_tokens``, ``dim``). ``kind="cache"`` reads
    :func:`read_text_cache` (memory-mapped when the vocabulary is the cache's own order, else only the rows used);
    every instruction must be in it and its ``[L, D]`` must be ``(text.max_tokens, text.dim)``. An empty
    ``text.path`` is an error, or -- ``allow_random`` (``init.allow_random``) -- hashed rows of the same shape.
    Put the table on device once and gather ``table[batch["instruction_id"]]`` inside the jitted step.
    """
    shape = (int(text_cfg.max_tokens), int(text_cfg.dim))
    if text_cfg.kind == "hashed" or (text_cfg.kind == "cache" and not text_cfg.path and allow_random):
        return hashed_text_table(instructions, *shape)
    if text_cfg.kind != "cache":
        raise ConfigError(f"text.kind={text_cfg.kind!r}: use 'cache' or 'hashed'")
    if not text_cfg.path:
        raise MissingInputError(f"text.path is empty (text.kind='cache'): write the cache with `{EMBED_COMMAND}`")
    cached, table = read_text_cache(text_cfg.path)
    if tuple(table.shape[1:]) != shape:
        raise ConfigError(
            f"text cache {text_cfg.path}/embeddings.npy holds [L, D] = {tuple(table.shape[1:])} rows but "
            f"(text.max_tokens, text.dim) = {shape}: re-run embed_text with --max_length={shape[0]} and the "
            "Cosmos-Reason1 model the video DiT was trained with, or fix the config"
        )
    if list(instructions) == cached:
        return table
    row = {t: i for i, t in enumerate(cached)}
    missing = [t for t in instructions if t not in row]
    if missing:
        raise DataError(
            f"text cache {text_cfg.path}/instructions.json lacks {len(missing)} instruction(s) of the data, e.g. "
            f"{missing[:3]}: re-run `{EMBED_COMMAND}` on the run's data"
        )
    return np.asarray(table[[row[t] for t in instructions]])
