"""Cosmos-Reason1 text embeddings of instructions, and the table the training step indexes.

Format (diffusers ``Cosmos2_5_PredictBasePipeline._get_prompt_embeds``): chat = system "You are a helpful
assistant who will provide prompts to an image generator." + user prompt, ``add_generation_prompt=False``,
padded/truncated to 512 tokens; Qwen2.5-VL hidden states 1..L (every layer output, not the embeddings),
each normalised over features ``(h - mean) / (std + 1e-8)`` with the unbiased std, concatenated:
``[512, 28 * 3584 = 100352]`` for the 7B model.

Cache on disk (``python -m agra_jax.data.embed_text``): ``DIR/instructions.json`` (the sorted vocabulary,
row order) and ``DIR/embeddings.npy`` ``[V, 512, D]`` (float16 by default, memory-mapped on load).
"""

from __future__ import annotations

import json
import os

import numpy as np

from agra_jax.data.config import DataError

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
    import torch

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
    os.makedirs(cache_dir, exist_ok=True)
    with open(os.path.join(cache_dir, "instructions.json"), "w") as f:
        json.dump(list(texts), f, indent=1)
    np.save(os.path.join(cache_dir, "embeddings.npy"), embeddings.astype(dtype))


def load_text_table(cache_dir: str, vocab: list[str] | None = None) -> np.ndarray:
    """``[V, L, D]`` rows in ``vocab`` order (the pipeline's ``instruction_id``), memory-mapped when possible.

    Put it on device once (``jax.device_put(table.astype(bf16), replicated)``) and gather
    ``table[batch["instruction_id"]]`` inside the jitted step.
    """
    names = os.path.join(cache_dir, "instructions.json")
    arr_path = os.path.join(cache_dir, "embeddings.npy")
    if not (os.path.exists(names) and os.path.exists(arr_path)):
        raise DataError(f"text cache {cache_dir} lacks instructions.json/embeddings.npy: run agra_jax.data.embed_text")
    with open(names) as f:
        cached = json.load(f)
    table = np.load(arr_path, mmap_mode="r")
    if vocab is None or list(vocab) == cached:
        return table
    row = {t: i for i, t in enumerate(cached)}
    missing = [t for t in vocab if t not in row]
    if missing:
        raise DataError(
            f"text cache {names} lacks {len(missing)} instruction(s), e.g. {missing[:3]}: re-run embed_text"
        )
    return np.asarray(table[[row[t] for t in vocab]])
