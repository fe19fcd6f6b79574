"""``python -m agra_jax.layouts``: a user's inputs in miniature, written by the libraries that publish them.

Random weights in the public layouts (diffusers ``CosmosTransformer3DModel`` and ``AutoencoderKLWan``,
transformers ``Dinov2Model`` and ``Qwen2_5_VLForConditionalGeneration`` with a Qwen-style chat-template
tokenizer, all via ``save_pretrained``) at the widths of ``real:scale=tiny`` / ``sim:scale=tiny``, a LeRobot
v2.1 dataset with a GR00T ``meta/modality.json`` (video at 96x128, not the model's 64x112) and an RLDS dataset
(a tfds builder's output).

    python -m agra_jax.layouts --out=DIR   # DIR/{cosmos,wan_vae,dinov2,qwen,robot,rlds}; prints the paths

Nothing is downloaded: the tokenizer is a byte-level BPE trained here on the data's instructions. The weights
need ``pip install "agra_jax[torch]"``, the RLDS set ``agra_jax[rlds]`` (or ``--no-rlds``).
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np

from agra_jax import cli
from agra_jax.config.errors import ConfigError
from agra_jax.data.synthetic import TASKS, write_lerobot

EXTRAS = {"tensorflow": "rlds", "tensorflow_datasets": "rlds", "importlib_resources": "rlds"}  # else "torch"

# The miniature's widths (configs/*.py:scale=tiny: model.preset=tiny, vae.preset=micro, target.size=tiny).
COSMOS = dict(  # agra_jax.models.video_dit_config "tiny" at the WAM tiny preset's 8 layers
    in_channels=17,
    out_channels=16,
    num_attention_heads=2,
    attention_head_dim=24,
    num_layers=8,
    mlp_ratio=4.0,
    text_embed_dim=32,
    adaln_lora_dim=16,
    max_size=(16, 64, 64),
    patch_size=(1, 2, 2),
    rope_scale=(1.0, 3.0, 3.0),
    concat_padding_mask=True,
    extra_pos_embed_type=None,
    use_crossattn_projection=True,
    crossattn_proj_in_channels=48,  # = Qwen layers x hidden below: the text cache's D
    encoder_hidden_states_channels=32,
)
WAN_VAE = dict(  # the "micro" preset: Wan2.1's blocks at base_dim 4
    base_dim=4,
    z_dim=16,
    dim_mult=[1, 2, 4, 4],
    num_res_blocks=2,
    attn_scales=[],
    temperal_downsample=[False, True, True],
)
DINOV2 = dict(  # target.size=tiny: WAMConfig tiny target_dim 20, 2 layers, patch 8 on a 64 px input
    hidden_size=20, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2, patch_size=8, image_size=64
)
QWEN_TEXT = dict(
    hidden_size=24, intermediate_size=48, num_hidden_layers=2, num_attention_heads=2, num_key_value_heads=1
)
QWEN_VISION = dict(
    depth=1, hidden_size=16, intermediate_size=32, num_heads=2, out_hidden_size=24, fullatt_block_indexes=[0]
)

# Qwen2.5-VL-7B-Instruct's published chat template (the Cosmos pipeline's text format relies on it).
CHAT_TEMPLATE = (
    "{% set image_count = namespace(value=0) %}{% set video_count = namespace(value=0) %}"
    "{% for message in messages %}{% if loop.first and message['role'] != 'system' %}<|im_start|>system\n"
    "You are a helpful assistant.<|im_end|>\n{% endif %}<|im_start|>{{ message['role'] }}\n"
    "{% if message['content'] is string %}{{ message['content'] }}<|im_end|>\n"
    "{% else %}{% for content in message['content'] %}"
    "{% if content['type'] == 'image' or 'image' in content or 'image_url' in content %}"
    "{% set image_count.value = image_count.value + 1 %}{% if add_vision_id %}Picture {{ image_count.value }}: "
    "{% endif %}<|vision_start|><|image_pad|><|vision_end|>"
    "{% elif content['type'] == 'video' or 'video' in content %}{% set video_count.value = video_count.value + 1 %}"
    "{% if add_vision_id %}Video {{ video_count.value }}: {% endif %}<|vision_start|><|video_pad|><|vision_end|>"
    "{% elif 'text' in content %}{{ content['text'] }}{% endif %}{% endfor %}<|im_end|>\n"
    "{% endif %}{% endfor %}{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}"
)
QWEN_SPECIAL = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

LEROBOT_LENGTHS = (26, 22, 30)
LEROBOT_VIDEO = (96, 128)  # the camera's size; the model sees 64x112
RLDS_LENGTHS = (24, 20)
RLDS_IMAGE = (40, 72)
RLDS_TASKS = ("stack the green block", "push the button")


def randomize_(module, seed: int = 0, std: float = 0.08) -> None:
    """Give every parameter of a torch module random values (norm weights around 1): nothing trivially zero."""
    import torch  # optional: agra_jax[torch]

    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=gen, dtype=torch.float32) * std
            norm = name.endswith(("norm.weight", "norm_q.weight", "norm_k.weight", "gamma"))
            p.copy_(1.0 + noise if norm or (".norm" in name and p.ndim == 1) else noise)


def write_cosmos(path: str, seed: int = 1) -> str:
    import diffusers  # optional: agra_jax[torch]

    from agra_jax.torch_ref.policy import ensure_cosmos_resize

    ensure_cosmos_resize()  # torchvision does not import beside a CPU-only torch
    model = diffusers.CosmosTransformer3DModel(**COSMOS)
    randomize_(model, seed=seed)  # every tensor non-trivial (diffusers zero-initialises some)
    model.save_pretrained(path)
    return path


def write_wan_vae(path: str) -> str:
    import diffusers  # optional: agra_jax[torch]
    import torch

    torch.manual_seed(2)
    diffusers.AutoencoderKLWan(**WAN_VAE).save_pretrained(path)
    return path


def write_dinov2(path: str, seed: int = 3) -> str:
    import transformers  # optional: agra_jax[torch]

    model = transformers.Dinov2Model(transformers.Dinov2Config(**DINOV2))
    randomize_(model, seed=seed, std=0.05)
    model.save_pretrained(path)
    return path


def write_qwen(path: str, corpus: list[str]) -> str:
    """A random ``Qwen2_5_VLForConditionalGeneration`` (text width 2 layers x 24 = 48) and a byte-level BPE
    tokenizer trained on ``corpus`` with Qwen's special tokens, pad token and chat template."""
    import torch  # optional: agra_jax[torch]
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

    from agra_jax.data.text import SYSTEM_PROMPT

    bpe = Tokenizer(models.BPE())
    bpe.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    bpe.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=512, special_tokens=list(QWEN_SPECIAL), initial_alphabet=pre_tokenizers.ByteLevel.alphabet()
    )
    bpe.train_from_iterator([SYSTEM_PROMPT, "system user assistant", *corpus], trainer)
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, eos_token="<|im_end|>", pad_token="<|endoftext|>")
    tokenizer.chat_template = CHAT_TEMPLATE
    tokenizer.save_pretrained(path)
    ids = {t: tokenizer.convert_tokens_to_ids(t) for t in QWEN_SPECIAL}
    head_dim = QWEN_TEXT["hidden_size"] // QWEN_TEXT["num_attention_heads"]
    text = dict(
        QWEN_TEXT,
        vocab_size=bpe.get_vocab_size(),
        max_position_embeddings=1024,
        rope_parameters={"rope_type": "default", "rope_theta": 1e6, "mrope_section": [head_dim // 6] * 3},
        bos_token_id=ids["<|endoftext|>"],
        eos_token_id=ids["<|im_end|>"],
        pad_token_id=ids["<|endoftext|>"],
    )
    config = Qwen2_5_VLConfig(
        text_config=text,
        vision_config=QWEN_VISION,
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    torch.manual_seed(4)
    Qwen2_5_VLForConditionalGeneration(config).save_pretrained(path)
    return path


def write_robot(path: str) -> str:
    """LeRobot v2.1, h264, GR00T modality.json (state arm+hand 5-D, action 4-D), two tasks."""
    return write_lerobot(path, list(LEROBOT_LENGTHS), size=LEROBOT_VIDEO)


def rlds_step(ep: int, t: int, n: int) -> dict:
    h, w = RLDS_IMAGE
    image = np.zeros((h, w, 3), np.uint8)
    image[..., 0] = 8 * t + 40 * ep
    image[..., 1] = np.linspace(0, 200, w, dtype=np.uint8)[None, :]
    image[..., 2] = np.linspace(0, 200, h, dtype=np.uint8)[:, None]
    return {
        "observation": {
            "image": image,
            "state": np.array([np.sin(0.3 * t + ep), np.cos(0.2 * t), 0.1 * ep], np.float32),
        },
        "action": np.array([np.cos(0.3 * t + ep), 0.05 * t - 0.5], np.float32),
        "language_instruction": RLDS_TASKS[ep % len(RLDS_TASKS)],
        "is_first": t == 0,
        "is_last": t == n - 1,
    }


def write_rlds(path: str) -> str:
    """A tfds ``GeneratorBasedBuilder``'s array_record output (Open-X-style steps); returns the version dir."""
    import tensorflow_datasets as tfds  # writing needs tensorflow: agra_jax[rlds]

    class MiniRlds(tfds.core.GeneratorBasedBuilder):
        VERSION = tfds.core.Version("1.0.0")

        def _info(self):
            steps = tfds.features.Dataset(
                {
                    "observation": {
                        "image": tfds.features.Image(shape=(*RLDS_IMAGE, 3), encoding_format="png"),
                        "state": tfds.features.Tensor(shape=(3,), dtype=np.float32),
                    },
                    "action": tfds.features.Tensor(shape=(2,), dtype=np.float32),
                    "language_instruction": tfds.features.Text(),
                    "is_first": np.bool_,
                    "is_last": np.bool_,
                }
            )
            return tfds.core.DatasetInfo(builder=self, features=tfds.features.FeaturesDict({"steps": steps}))

        def _split_generators(self, dl_manager):
            return {"train": self._generate_examples()}

        def _generate_examples(self):
            for ep, n in enumerate(RLDS_LENGTHS):
                yield ep, {"steps": [rlds_step(ep, t, n) for t in range(n)]}

    builder = MiniRlds(data_dir=path, file_format="array_record")
    builder.download_and_prepare()
    return str(builder.data_dir)


def write_weights(out: str) -> dict[str, str]:
    """The four public weight layouts under ``out``; ``{kind: path}``."""
    return {
        "cosmos": write_cosmos(os.path.join(out, "cosmos")),
        "wan_vae": write_wan_vae(os.path.join(out, "wan_vae")),
        "dinov2": write_dinov2(os.path.join(out, "dinov2")),
        "qwen": write_qwen(os.path.join(out, "qwen"), [*TASKS, *RLDS_TASKS]),
    }


def write_all(out: str, rlds: bool = True) -> dict[str, str]:
    """Weights and datasets under ``out``; ``{name: path}`` (also written to ``out/layouts.json``)."""
    paths = write_weights(out)
    paths["robot"] = write_robot(os.path.join(out, "robot"))
    if rlds:
        paths["rlds"] = write_rlds(os.path.join(out, "rlds"))
    with open(os.path.join(out, "layouts.json"), "w") as fh:
        json.dump(paths, fh, indent=2)
    return paths


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m agra_jax.layouts", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="directory to write (created)")
    p.add_argument("--no-rlds", action="store_true", help="skip the RLDS dataset (needs agra_jax[rlds])")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    try:
        paths = write_all(args.out, rlds=not args.no_rlds)
    except ModuleNotFoundError as err:
        extra = EXTRAS.get((err.name or "").split(".")[0], "torch")
        raise ConfigError(f'python -m agra_jax.layouts needs {err.name}: pip install "agra_jax[{extra}]"') from None
    print(json.dumps(paths, indent=2))


if __name__ == "__main__":
    cli.main(main)
