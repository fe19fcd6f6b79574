"""``python -m agra_jax.data.embed_text``: embed every unique instruction once (Cosmos-Reason1 format).

    python -m agra_jax.data.embed_text --config=configs/sim.py --model=/weights/Cosmos-Reason1-7B \
        [--tokenizer=/weights/Qwen2.5-VL-7B-Instruct] --out=WORKDIR/text [--device=cuda] [--dtype=float16]
    python -m agra_jax.data.embed_text --instructions=list.json --model=... --out=...

Weights are read from local directories only (safetensors). The instruction list comes from the config's
data mixture (``pipeline.instruction_vocab``) or a JSON list; see ``text`` for the format and cache layout.
"""

from __future__ import annotations

import json

from agra_jax.data.config import DataConfigError
from agra_jax.data.text import encode, save_text_cache


def load_encoder(model_path: str, tokenizer_path: str = "", device: str = "cpu", torch_dtype: str = "bfloat16"):
    """A transformers ``Qwen2_5_VLForConditionalGeneration`` and its tokenizer from local directories."""
    import torch
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_path, dtype=getattr(torch, torch_dtype), use_safetensors=True, local_files_only=True
    )
    tokenizer = AutoTokenizer.from_pretrained(tokenizer_path or model_path, local_files_only=True)
    return model.to(device).eval(), tokenizer


def main(argv) -> None:
    from absl import flags

    f = flags.FLAGS
    if f.instructions:
        with open(f.instructions) as fh:
            texts = sorted(set(json.load(fh)))
    elif f.config is not None:
        from agra_jax.data.pipeline import instruction_vocab

        cfg = f.config
        texts = instruction_vocab(cfg.data if "data" in cfg else cfg)
    else:
        raise DataConfigError("give --config=... or --instructions=list.json")
    model, tokenizer = load_encoder(f.model, f.tokenizer, f.device, f.torch_dtype)
    embeddings = encode(texts, model, tokenizer, max_length=f.max_length, batch_size=f.batch_size)
    save_text_cache(f.out, texts, embeddings, dtype=f.dtype)
    print(f"wrote {len(texts)} instruction embeddings {embeddings.shape[1:]} to {f.out}")


def _define_flags() -> None:
    from absl import flags
    from ml_collections import config_flags

    config_flags.DEFINE_config_file("config", None, "training config (uses its data block)", lock_config=False)
    flags.DEFINE_string("instructions", "", "JSON list of instructions instead of --config")
    flags.DEFINE_string("model", None, "local Cosmos-Reason1 / Qwen2.5-VL directory", required=True)
    flags.DEFINE_string("tokenizer", "", "local tokenizer directory (default: --model)")
    flags.DEFINE_string("out", None, "cache directory", required=True)
    flags.DEFINE_string("device", "cpu", "torch device")
    flags.DEFINE_string("torch_dtype", "bfloat16", "model dtype")
    flags.DEFINE_string("dtype", "float16", "stored dtype: float16 | float32")
    flags.DEFINE_integer("max_length", 512, "tokens per instruction")
    flags.DEFINE_integer("batch_size", 4, "instructions per forward pass")


if __name__ == "__main__":
    from absl import app

    _define_flags()
    app.run(main)
