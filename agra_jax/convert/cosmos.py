"""Cosmos-Predict2.5 DiT weights: diffusers ``CosmosTransformer3DModel`` and NVIDIA's original
(``net.``-prefixed ``MinimalV1LVGDiT``) key formats <-> our Flax ``VideoDiT`` tree."""

from __future__ import annotations

import re

import jax
import numpy as np

from agra_jax.convert.io import StateDict, read_config, read_state_dict
from agra_jax.convert.keymaps import IDENTITY, LINEAR, Rule, Transform, torch_to_flax
from agra_jax.models.video_dit import VideoDiT, init_video_dit
from agra_jax.models.video_dit_config import VideoDiTConfig

B = "blocks/block"
_ATTN_NVIDIA = {1: "self_attn", 2: "cross_attn"}
_NORM_NVIDIA = {1: "adaln_modulation_self_attn", 2: "adaln_modulation_cross_attn", 3: "adaln_modulation_mlp"}

# (diffusers key, NVIDIA key without "net.", Flax path, transform) -- the one table both ways.
_TABLE: list[tuple[str, str, str, Transform]] = [
    ("patch_embed.proj.weight", "x_embedder.proj.1.weight", "patch_embed/kernel", LINEAR),
    ("time_embed.t_embedder.linear_1.weight", "t_embedder.1.linear_1.weight", "time_embed_linear_1/kernel", LINEAR),
    ("time_embed.t_embedder.linear_2.weight", "t_embedder.1.linear_2.weight", "time_embed_linear_2/kernel", LINEAR),
    ("time_embed.norm.weight", "t_embedding_norm.weight", "time_embed_norm/scale", IDENTITY),
    ("crossattn_proj.0.weight", "crossattn_proj.0.weight", "crossattn_proj/kernel", LINEAR),
    ("crossattn_proj.0.bias", "crossattn_proj.0.bias", "crossattn_proj/bias", IDENTITY),
    ("norm_out.linear_1.weight", "final_layer.adaln_modulation.1.weight", "norm_out/linear_1/kernel", LINEAR),
    ("norm_out.linear_2.weight", "final_layer.adaln_modulation.2.weight", "norm_out/linear_2/kernel", LINEAR),
    ("proj_out.weight", "final_layer.linear.weight", "proj_out/kernel", LINEAR),
    (
        "transformer_blocks.{layer}.ff.net.0.proj.weight",
        "blocks.{layer}.mlp.layer1.weight",
        f"{B}/ff/proj_in/kernel",
        LINEAR,
    ),
    (
        "transformer_blocks.{layer}.ff.net.2.weight",
        "blocks.{layer}.mlp.layer2.weight",
        f"{B}/ff/proj_out/kernel",
        LINEAR,
    ),
]
for _a, _name in _ATTN_NVIDIA.items():
    for _p in "qkv":
        _TABLE.append(
            (
                f"transformer_blocks.{{layer}}.attn{_a}.to_{_p}.weight",
                f"blocks.{{layer}}.{_name}.{_p}_proj.weight",
                f"{B}/attn{_a}/to_{_p}/kernel",
                LINEAR,
            )
        )
    _TABLE.append(
        (
            f"transformer_blocks.{{layer}}.attn{_a}.to_out.0.weight",
            f"blocks.{{layer}}.{_name}.output_proj.weight",
            f"{B}/attn{_a}/to_out/kernel",
            LINEAR,
        )
    )
    for _p in "qk":
        _TABLE.append(
            (
                f"transformer_blocks.{{layer}}.attn{_a}.norm_{_p}.weight",
                f"blocks.{{layer}}.{_name}.{_p}_norm.weight",
                f"{B}/attn{_a}/norm_{_p}/scale",
                IDENTITY,
            )
        )
for _n, _name in _NORM_NVIDIA.items():
    for _m in (1, 2):
        _TABLE.append(
            (
                f"transformer_blocks.{{layer}}.norm{_n}.linear_{_m}.weight",
                f"blocks.{{layer}}.{_name}.{_m}.weight",
                f"{B}/norm{_n}/linear_{_m}/kernel",
                LINEAR,
            )
        )

FORMATS = ("diffusers", "nvidia")
# Buffers and Transformer-Engine state the original checkpoints carry that are not parameters.
NVIDIA_IGNORE = (r"^pos_embedder\.", r"^accum_", r"_extra_state$", r"^logvar\.")


def rules(fmt: str) -> list[Rule]:
    if fmt not in FORMATS:
        raise ValueError(f"cosmos key format {fmt!r} unknown; choose one of {FORMATS}")
    column = 0 if fmt == "diffusers" else 1
    return [Rule(row[column], row[2], row[3]) for row in _TABLE]


def detect_format(state_dict: StateDict) -> str:
    keys = list(state_dict)
    if any(k.startswith("transformer_blocks.") for k in keys):
        return "diffusers"
    if any(re.match(r"^(net\.)?blocks\.\d+\.self_attn\.", k) for k in keys):
        return "nvidia"
    raise ValueError("weights are neither diffusers (transformer_blocks.*) nor NVIDIA (net.blocks.*) Cosmos keys")


def strip_net_prefix(state_dict: StateDict) -> StateDict:
    """NVIDIA keys without their ``net.`` prefix; keys without it stay (and must then match a rule or the ignore
    list: nothing is dropped unseen)."""
    out = {k.removeprefix("net."): v for k, v in state_dict.items()}
    if len(out) != len(state_dict):
        both = sorted(k for k in state_dict if k.startswith("net.") and k.removeprefix("net.") in state_dict)
        raise ValueError(f"keys present with and without the net. prefix: {both[:3]}")
    return out


def infer_config(state_dict: StateDict, fmt: str, **overrides) -> VideoDiTConfig:
    """Read the architecture off tensor shapes (for files without a config.json)."""

    def get(key: str) -> np.ndarray:
        if fmt == "nvidia":
            row = next(r for r in _TABLE if r[0].replace("{layer}", "0") == key)
            key = row[1].replace("{layer}", "0")
        if key not in state_dict:
            raise ValueError(f"cannot infer the Cosmos config: key {key!r} missing")
        return state_dict[key]

    layer_re = re.compile(r"^(?:transformer_blocks|blocks)\.(\d+)\.")
    layers = {int(m.group(1)) for k in state_dict if (m := layer_re.match(k))}
    hidden, patch_in = get("patch_embed.proj.weight").shape
    head_dim = get("transformer_blocks.0.attn1.norm_q.weight").shape[0]
    lora = get("transformer_blocks.0.norm1.linear_1.weight").shape[0]
    text_dim = get("transformer_blocks.0.attn2.to_k.weight").shape[1]
    mlp = get("transformer_blocks.0.ff.net.0.proj.weight").shape[0]
    out_features = get("proj_out.weight").shape[0]
    has_proj = any(k.startswith("crossattn_proj.") for k in state_dict)
    patch = overrides.get("patch_size", (1, 2, 2))
    per = patch[0] * patch[1] * patch[2]
    out_channels = out_features // per
    extra = patch_in // per - out_channels
    kwargs = dict(
        num_layers=max(layers) + 1,
        num_heads=hidden // head_dim,
        head_dim=head_dim,
        mlp_ratio=mlp / hidden,
        latent_channels=out_channels,
        out_channels=out_channels,
        condition_mask_channel=extra >= 1,
        padding_mask_channel=extra >= 2,
        adaln_lora_dim=lora,
        text_dim=text_dim,
        use_crossattn_projection=has_proj,
        text_in_dim=state_dict["crossattn_proj.0.weight"].shape[1] if has_proj else text_dim,
    )
    kwargs.update(overrides)
    return VideoDiTConfig(**kwargs).validate()


def abstract_params(cfg: VideoDiTConfig) -> dict:
    """Parameter shapes via ``jax.eval_shape`` (no allocation), unboxed."""
    shapes = jax.eval_shape(lambda: init_video_dit(cfg, jax.random.PRNGKey(0))[1])
    return jax.tree_util.tree_map(lambda x: getattr(x, "value", x), shapes, is_leaf=lambda x: hasattr(x, "value"))[
        "params"
    ]


def load(path: str, **overrides) -> tuple[VideoDiT, dict]:
    """Load a diffusers directory / safetensors file / NVIDIA ``.pt`` into ``(VideoDiT, variables)``.

    ``overrides`` set :class:`VideoDiTConfig` fields (e.g. ``qk_norm_eps``, ``dtype``, ``remat``).
    """
    state = read_state_dict(path, weights_name="diffusion_pytorch_model")
    fmt = detect_format(state)
    if fmt == "nvidia":
        state = strip_net_prefix(state)
    config_json = read_config(path)
    if config_json.get("_class_name") == "CosmosTransformer3DModel":
        cfg = VideoDiTConfig.from_diffusers(config_json, **overrides)
    else:
        cfg = infer_config(state, fmt, **overrides)
    params = torch_to_flax(
        state, rules(fmt), abstract_params(cfg), ignore=NVIDIA_IGNORE if fmt == "nvidia" else (), source=path
    )
    return VideoDiT(cfg), {"params": jax.tree_util.tree_map(jax.numpy.asarray, params)}
