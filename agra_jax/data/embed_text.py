"""``python -m agra_jax.data.embed_text``: embed every unique instruction once (Cosmos-Reason1 format).

    python -m agra_jax.data.embed_text --config=configs/sim.py --model=/weights/Cosmos-Reason1-7B \
        [--tokenizer=/weights/Qwen2.5-VL-7B-Instruct] --out=WORKDIR/text [--device=cuda] [--dtype=float16]
    python -m agra_jax.data.embed_text --instructions=list.json --model=... --out=...

Weights are read from local directories only (safetensors). The instruction list comes from the config's
data mixture (``pipeline.instruction_vocab``; ``--config.data.sources='[...]'`` overrides work) or a JSON list.
With ``--config`` the token count defaults to its ``text.max_tokens`` and the model's width must give its
``text.dim``. See ``text`` for the format and cache layout.
"""

from __future__ import annotations

import json

from absl import flags

from agra_jax import cli
from agra_jax.config.errors import ConfigError
from agra_jax.config.loader import define_config
from agra_jax.data.pipeline import instruction_vocab
from agra_jax.data.text import MAX_LENGTH, check_chat_template, encode, save_text_cache


def load_encoder(model_path: str, tokenizer_path: str = "", device: str = "cpu", torch_dtype: str = "bfloat16"):
    """A transformers ``Qwen2_5_VLForConditionalGeneration`` and its tokenizer from local directories."""
    import torch  # optional dependency: only this command runs the text encoder
    from transformers import AutoTokenizer, Qwen2_5_VLForConditionalGeneration  # optional: only to embed text

    tokenizer = AutoTokenizer.from_pretrained(tokenizer_path or model_path, local_files_only=True)
    check_chat_template(tokenizer, tokenizer_path or model_path)  # before reading the (7B) weights
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_path, dtype=getattr(torch, torch_dtype), use_safetensors=True, local_files_only=True
    )
    return model.to(device).eval(), tokenizer


def embedding_width(model) -> int:
    """``D`` of the cache: every decoder layer's hidden state, concatenated."""
    text = getattr(model.config, "text_config", model.config)
    return int(text.num_hidden_layers * text.hidden_size)


def main(argv) -> None:
    f = flags.FLAGS
    max_length = f.max_length
    if f.instructions:
        with open(f.instructions) as fh:
            texts = sorted(set(json.load(fh)))
    elif f.config is not None:
        cfg = f.config
        texts = instruction_vocab(cfg.data if "data" in cfg else cfg)
        if not max_length and "text" in cfg:
            max_length = int(cfg.text.max_tokens)
    else:
        raise ConfigError("give --config=... or --instructions=list.json")
    model, tokenizer = load_encoder(f.model, f.tokenizer, f.device, f.torch_dtype)
    if f.config is not None and "text" in f.config and embedding_width(model) != f.config.text.dim:
        raise ConfigError(
            f"--model={f.model} embeds to D={embedding_width(model)} but the config's text.dim={f.config.text.dim}: "
            "use the Cosmos-Reason1 model the video DiT's text projection was trained with, or fix text.dim"
        )
    embeddings = encode(texts, model, tokenizer, max_length=max_length or MAX_LENGTH, batch_size=f.batch_size)
    save_text_cache(f.out, texts, embeddings, dtype=f.dtype)
    print(f"wrote {len(texts)} instruction embeddings {embeddings.shape[1:]} to {f.out}")


def _define_flags() -> None:
    define_config(help_string="training config (uses its data and text blocks)")
    flags.DEFINE_string("instructions", "", "JSON list of instructions instead of --config")
    flags.DEFINE_string("model", None, "local Cosmos-Reason1 / Qwen2.5-VL directory", required=True)
    flags.DEFINE_string("tokenizer", "", "local tokenizer directory (default: --model)")
    flags.DEFINE_string("out", None, "cache directory", required=True)
    flags.DEFINE_string("device", "cpu", "torch device")
    flags.DEFINE_string("torch_dtype", "bfloat16", "model dtype")
    flags.DEFINE_string("dtype", "float16", "stored dtype: float16 | float32")
    flags.DEFINE_integer("max_length", 0, f"tokens per instruction (0: config's text.max_tokens, else {MAX_LENGTH})")
    flags.DEFINE_integer("batch_size", 4, "instructions per forward pass")


if __name__ == "__main__":
    _define_flags()
    cli.absl_main(main)
