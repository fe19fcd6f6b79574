"""DINOv2 and SigLIP vision-tower weights -> our Flax ``VisionTransformer`` tree (strict).

Accepted DINOv2 key formats (all normalised to the HF *file* names, then one rule table):

- HF hub / ``save_pretrained`` files (the v4 names that transformers 5 still writes):
  ``embeddings.patch_embeddings.projection.weight``, ``encoder.layer.{i}.attention.attention.query.weight``,
  ``layer_scale1.lambda1``, ``mlp.weights_in`` (fused SwiGLU ``[x1 | x2]``) / ``mlp.weights_out``.
  A ``dinov2.`` / ``dinov2_with_registers.`` prefix (task-head checkpoints) is stripped and ``classifier.*``
  ignored.
- transformers 5 in-memory names (``state_dict()`` of a v5 model): ``attention.{q,k,v,o}_proj``,
  ``mlp.{gate,up,down}_proj``; ``gate_proj``/``up_proj`` are re-fused into ``weights_in``.
- official torch.hub ``.pth`` (``DinoVisionTransformer.state_dict()``): ``blocks.{i}.attn.qkv`` (fused, rows
  ``[q | k | v]``, split here), ``ls1.gamma``, ``mlp.w12/w3``, ``norm.*``; chunked ``blocks.{c}.{i}`` too.

SigLIP: ``SiglipVisionModel`` files (no prefix) or full ``SiglipModel`` checkpoints (``vision_model.`` prefix;
``text_model.*``, ``logit_scale``, ``logit_bias`` ignored). SigLIP2 fixed-resolution checkpoints share it.
"""

from __future__ import annotations

import math
import re
from typing import Any

import jax
import numpy as np

from agra_jax.convert.io import StateDict, read_config, read_state_dict
from agra_jax.convert.keymaps import CONV2D, IDENTITY, LINEAR, Rule, Transform, torch_to_flax
from agra_jax.models.target_encoder_config import (
    SIGLIP_MEAN,
    SIGLIP_STD,
    TargetEncoderConfig,
    swiglu_hidden,
)
from agra_jax.models.target_encoders import VisionTransformer, abstract_params

TOKEN = Transform("token", lambda x: x.reshape(x.shape[-1]), lambda x: x.reshape(1, 1, -1))  # (1,1,D) <-> (D,)
MASK = Transform("mask_token", lambda x: x.reshape(x.shape[-1]), lambda x: x.reshape(1, -1))  # (1,D) <-> (D,)
LEAD = Transform("drop_lead", lambda x: x[0], lambda x: x[None])  # (1,N,D) <-> (N,D)

L = "encoder.layer.{layer}"
DINOV2_RULES: list[Rule] = [
    Rule("embeddings.cls_token", "cls_token", TOKEN),
    Rule("embeddings.mask_token", "mask_token", MASK),
    Rule("embeddings.position_embeddings", "pos_embed", LEAD),
    Rule("embeddings.register_tokens", "register_tokens", LEAD),
    Rule("embeddings.patch_embeddings.projection.weight", "patch_embed/kernel", CONV2D),
    Rule("embeddings.patch_embeddings.projection.bias", "patch_embed/bias"),
    Rule(f"{L}.layer_scale1.lambda1", "blocks/ls1"),
    Rule(f"{L}.layer_scale2.lambda1", "blocks/ls2"),
    Rule("layernorm.weight", "norm/scale"),
    Rule("layernorm.bias", "norm/bias"),
]
for _torch, _flax in [
    ("attention.attention.query", "attn/query"),
    ("attention.attention.key", "attn/key"),
    ("attention.attention.value", "attn/value"),
    ("attention.output.dense", "attn/out"),
    ("mlp.fc1", "mlp/fc1"),
    ("mlp.fc2", "mlp/fc2"),
    ("mlp.weights_in", "mlp/w12"),
    ("mlp.weights_out", "mlp/w3"),
]:
    DINOV2_RULES += [
        Rule(f"{L}.{_torch}.weight", f"blocks/{_flax}/kernel", LINEAR),
        Rule(f"{L}.{_torch}.bias", f"blocks/{_flax}/bias"),
    ]
for _n in (1, 2):
    DINOV2_RULES += [
        Rule(f"{L}.norm{_n}.weight", f"blocks/norm{_n}/scale"),
        Rule(f"{L}.norm{_n}.bias", f"blocks/norm{_n}/bias"),
    ]

S = "encoder.layers.{layer}"
SIGLIP_RULES: list[Rule] = [
    Rule("embeddings.patch_embedding.weight", "patch_embed/kernel", CONV2D),
    Rule("embeddings.patch_embedding.bias", "patch_embed/bias"),
    Rule("embeddings.position_embedding.weight", "pos_embed", IDENTITY),
    Rule("head.probe", "head/probe", TOKEN),
    Rule("head.attention.in_proj_weight", "head/in_proj/kernel", LINEAR),
    Rule("head.attention.in_proj_bias", "head/in_proj/bias"),
]
for _torch, _flax in [
    (f"{S}.layer_norm1", "blocks/norm1"),
    (f"{S}.layer_norm2", "blocks/norm2"),
    ("post_layernorm", "norm"),
    ("head.layernorm", "head/layernorm"),
]:
    SIGLIP_RULES += [Rule(f"{_torch}.weight", f"{_flax}/scale"), Rule(f"{_torch}.bias", f"{_flax}/bias")]
for _torch, _flax in [
    (f"{S}.self_attn.q_proj", "blocks/attn/query"),
    (f"{S}.self_attn.k_proj", "blocks/attn/key"),
    (f"{S}.self_attn.v_proj", "blocks/attn/value"),
    (f"{S}.self_attn.out_proj", "blocks/attn/out"),
    (f"{S}.mlp.fc1", "blocks/mlp/fc1"),
    (f"{S}.mlp.fc2", "blocks/mlp/fc2"),
    ("head.attention.out_proj", "head/out_proj"),
    ("head.mlp.fc1", "head/mlp/fc1"),
    ("head.mlp.fc2", "head/mlp/fc2"),
]:
    SIGLIP_RULES += [Rule(f"{_torch}.weight", f"{_flax}/kernel", LINEAR), Rule(f"{_torch}.bias", f"{_flax}/bias")]

# official DINOv2 name -> HF file name (after ``blocks.{c}.{i}`` chunks are flattened).
_OFFICIAL_RENAMES: list[tuple[str, str]] = [
    (r"^cls_token$", "embeddings.cls_token"),
    (r"^mask_token$", "embeddings.mask_token"),
    (r"^pos_embed$", "embeddings.position_embeddings"),
    (r"^register_tokens$", "embeddings.register_tokens"),
    (r"^patch_embed\.proj\.", "embeddings.patch_embeddings.projection."),
    (r"^blocks\.(\d+)\.attn\.proj\.", r"encoder.layer.\1.attention.output.dense."),
    (r"^blocks\.(\d+)\.ls(\d)\.gamma$", r"encoder.layer.\1.layer_scale\2.lambda1"),
    (r"^blocks\.(\d+)\.mlp\.w12\.", r"encoder.layer.\1.mlp.weights_in."),
    (r"^blocks\.(\d+)\.mlp\.w3\.", r"encoder.layer.\1.mlp.weights_out."),
    (r"^blocks\.(\d+)\.", r"encoder.layer.\1."),  # norm1/norm2/mlp.fc1/mlp.fc2 keep their names
    (r"^norm\.", "layernorm."),
]
# transformers 5 in-memory name -> HF file name (gate/up are fused separately).
_V5_RENAMES: list[tuple[str, str]] = [
    (r"\.attention\.q_proj\.", ".attention.attention.query."),
    (r"\.attention\.k_proj\.", ".attention.attention.key."),
    (r"\.attention\.v_proj\.", ".attention.attention.value."),
    (r"\.attention\.o_proj\.", ".attention.output.dense."),
    (r"\.mlp\.down_proj\.", ".mlp.weights_out."),
]
DINOV2_IGNORE = (r"^classifier\.",)
SIGLIP_IGNORE = (r"^text_model\.", r"^logit_scale$", r"^logit_bias$")


def _rename(key: str, table: list[tuple[str, str]]) -> str:
    for pattern, repl in table:
        new, n = re.subn(pattern, repl, key)
        if n:
            return new
    return key


def dinov2_to_hf_names(state: StateDict) -> tuple[StateDict, str]:
    """Normalise any accepted DINOv2 key format to HF file names; returns ``(state, format)``."""
    for prefix in ("dinov2_with_registers.", "dinov2."):
        if any(k.startswith(prefix) for k in state):
            state = {(k[len(prefix) :] if k.startswith(prefix) else k): v for k, v in state.items()}
    if any(k.startswith("embeddings.patch_embeddings.") for k in state):
        if not any(".attention.q_proj." in k or ".mlp.gate_proj." in k for k in state):
            return dict(state), "hf"
        out: StateDict = {}
        for key, value in state.items():
            m = re.match(r"^(.*)\.mlp\.(gate|up)_proj\.(weight|bias)$", key)
            if m:
                if m.group(2) == "gate":
                    up = f"{m.group(1)}.mlp.up_proj.{m.group(3)}"
                    if up not in state:
                        raise KeyError(f"{key} has no matching {up}")
                    out[f"{m.group(1)}.mlp.weights_in.{m.group(3)}"] = np.concatenate([value, state[up]], axis=0)
                continue
            out[_rename(key, _V5_RENAMES)] = value
        return out, "hf_v5_memory"
    if "patch_embed.proj.weight" in state or any(k.startswith("blocks.") for k in state):
        out = {}
        for key, value in state.items():
            key = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", key)  # BlockChunk: global indices inside
            m = re.match(r"^blocks\.(\d+)\.attn\.qkv\.(weight|bias)$", key)
            if m:
                if value.shape[0] % 3:
                    raise ValueError(f"{key}: fused qkv rows {value.shape[0]} not divisible by 3")
                for name, part in zip(("query", "key", "value"), np.split(value, 3, axis=0), strict=True):
                    out[f"encoder.layer.{m.group(1)}.attention.attention.{name}.{m.group(2)}"] = part
                continue
            out[_rename(key, _OFFICIAL_RENAMES)] = value
        return out, "official"
    raise ValueError(
        "weights are not DINOv2: expected HF keys (embeddings.patch_embeddings.*) or official keys (patch_embed.proj.*)"
    )


def _layers(state: StateDict, pattern: str) -> int:
    found = {int(m.group(1)) for k in state if (m := re.match(pattern, k))}
    if not found:
        raise ValueError(f"no transformer layers found (pattern {pattern})")
    return max(found) + 1


def _get(state: StateDict, key: str, source: str) -> np.ndarray:
    if key not in state:
        raise ValueError(f"{source}: key {key!r} missing; cannot infer the encoder config")
    return state[key]


def dinov2_config_from(state: StateDict, config_json: dict, fmt: str, source: str, **overrides: Any):
    """Architecture from ``config.json`` (HF) or from tensor shapes (official ``.pth``, heads = D / 64)."""
    d = _get(state, "embeddings.cls_token", source).shape[-1]
    n_pos = _get(state, "embeddings.position_embeddings", source).shape[-2] - 1
    regs = state["embeddings.register_tokens"].shape[-2] if "embeddings.register_tokens" in state else 0
    swiglu = "encoder.layer.0.mlp.weights_in.weight" in state
    mlp_key = "encoder.layer.0.mlp.weights_out.weight" if swiglu else "encoder.layer.0.mlp.fc1.weight"
    mlp_w = _get(state, mlp_key, source)
    kwargs: dict[str, Any] = dict(
        family="dinov2",
        hidden_size=d,
        num_layers=_layers(state, r"^encoder\.layer\.(\d+)\."),
        num_heads=d // 64,
        mlp_dim=mlp_w.shape[1] if swiglu else mlp_w.shape[0],
        ffn="swiglu" if swiglu else "mlp",
        patch_size=_get(state, "embeddings.patch_embeddings.projection.weight", source).shape[-1],
        pos_grid=math.isqrt(n_pos),
        num_registers=regs,
        pos_resize="antialias" if regs else ("offset" if fmt == "official" else "size"),
    )
    if config_json.get("model_type") in ("dinov2", "dinov2_with_registers"):
        if config_json.get("hidden_act", "gelu") != "gelu":
            raise ValueError(f"{source}: hidden_act {config_json['hidden_act']!r} unsupported (DINOv2 uses 'gelu')")
        if not config_json.get("qkv_bias", True):
            raise ValueError(f"{source}: qkv_bias=False is not a DINOv2 checkpoint layout")
        hidden = config_json.get("hidden_size", d)
        ratio = config_json.get("mlp_ratio", 4)
        kwargs.update(
            hidden_size=hidden,
            num_layers=config_json.get("num_hidden_layers", kwargs["num_layers"]),
            num_heads=config_json.get("num_attention_heads", kwargs["num_heads"]),
            mlp_dim=swiglu_hidden(hidden, ratio) if swiglu else int(hidden * ratio),
            patch_size=config_json.get("patch_size", kwargs["patch_size"]),
            layer_norm_eps=config_json.get("layer_norm_eps", 1e-6),
        )
    if n_pos != kwargs["pos_grid"] ** 2:
        raise ValueError(f"{source}: {n_pos} patch position embeddings do not form a square grid")
    kwargs.update(overrides)
    return TargetEncoderConfig(**kwargs).validate()


_SIGLIP_VISION_DEFAULTS = dict(
    hidden_size=768, intermediate_size=3072, num_hidden_layers=12, num_attention_heads=12, image_size=224, patch_size=16
)
_SIGLIP_HEADS_BY_WIDTH = {768: 12, 1024: 16, 1152: 16, 1536: 16}


def siglip_config_from(state: StateDict, config_json: dict, source: str, **overrides: Any) -> TargetEncoderConfig:
    """Architecture from the (vision) ``config.json``, or from shapes (heads: by width or ``num_heads=``)."""
    vision = config_json.get("vision_config", config_json) if config_json else {}
    if vision and vision.get("hidden_act", "gelu_pytorch_tanh") != "gelu_pytorch_tanh":
        raise ValueError(f"{source}: hidden_act {vision['hidden_act']!r} unsupported (SigLIP uses gelu_pytorch_tanh)")
    kernel = _get(state, "embeddings.patch_embedding.weight", source)
    d, patch = kernel.shape[0], kernel.shape[-1]
    grid = math.isqrt(_get(state, "embeddings.position_embedding.weight", source).shape[0])
    if vision:
        v = {**_SIGLIP_VISION_DEFAULTS, **vision}
        heads, image, eps = v["num_attention_heads"], v["image_size"], v.get("layer_norm_eps", 1e-6)
    else:
        heads, image, eps = overrides.get("num_heads", _SIGLIP_HEADS_BY_WIDTH.get(d)), grid * patch, 1e-6
        if heads is None:
            raise ValueError(f"{source}: no config.json and width {d} has no known head count; pass num_heads=")
    kwargs: dict[str, Any] = dict(
        family="siglip",
        hidden_size=d,
        num_layers=_layers(state, r"^encoder\.layers\.(\d+)\."),
        num_heads=heads,
        mlp_dim=_get(state, "encoder.layers.0.mlp.fc1.weight", source).shape[0],
        patch_size=patch,
        pos_grid=grid,
        layer_norm_eps=eps,
        pos_resize="size",
        use_head="head.probe" in state,
        image_size=(image, image),
        mean=SIGLIP_MEAN,
        std=SIGLIP_STD,
    )
    kwargs.update(overrides)
    return TargetEncoderConfig(**kwargs).validate()


def _finish(cfg: TargetEncoderConfig, state: StateDict, rules: list[Rule], ignore, source: str):
    params = torch_to_flax(state, rules, abstract_params(cfg), ignore=ignore, source=source)
    return VisionTransformer(cfg), {"params": jax.tree_util.tree_map(jax.numpy.asarray, params)}


def load_dinov2(path: str, **overrides: Any) -> tuple[VisionTransformer, dict]:
    """HF directory / safetensors or official ``.pth`` -> ``(VisionTransformer, variables)``.

    The position-embedding rule follows the source (official plain: ``"offset"``; HF ``Dinov2Model``:
    ``"size"``; registers: ``"antialias"``); ``overrides`` set any :class:`TargetEncoderConfig` field
    (``pos_resize``, ``image_size``, ``dtype``, ``param_dtype`` ...).
    """
    state, fmt = dinov2_to_hf_names(read_state_dict(path, weights_name="model"))
    cfg = dinov2_config_from(state, read_config(path), fmt, path, **overrides)
    return _finish(cfg, state, DINOV2_RULES, DINOV2_IGNORE, f"{path} ({fmt} DINOv2 keys, as HF file names)")


def load_siglip(path: str, **overrides: Any) -> tuple[VisionTransformer, dict]:
    """``SiglipVisionModel`` / ``SiglipModel`` directory or safetensors -> ``(VisionTransformer, variables)``."""
    state = read_state_dict(path, weights_name="model")
    if any(k.startswith("vision_model.") for k in state):
        state = {k[len("vision_model.") :] if k.startswith("vision_model.") else k: v for k, v in state.items()}
    if "embeddings.patch_embedding.weight" not in state:
        raise ValueError(f"{path}: not a SigLIP vision tower (no embeddings.patch_embedding.weight)")
    cfg = siglip_config_from(state, read_config(path), path, **overrides)
    return _finish(cfg, state, SIGLIP_RULES, SIGLIP_IGNORE, path)
