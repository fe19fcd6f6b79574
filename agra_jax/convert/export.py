"""JAX parameters -> PyTorch files (safetensors + config.json), by the same key tables as import.

``export_video_dit(params, cfg, out_dir, video_format="diffusers"|"nvidia", dtype="float32"|"bfloat16")``
writes ``config.json`` + ``diffusion_pytorch_model.safetensors`` that
``diffusers.CosmosTransformer3DModel.from_pretrained(out_dir)`` loads with no missing or unexpected
keys, or NVIDIA's ``net.``-prefixed keys (``model.safetensors``) for their tooling.

``export_vae`` (diffusers ``AutoencoderKLWan``), ``export_dinov2`` (transformers ``Dinov2Model`` /
``Dinov2WithRegistersModel``, hub file names) and ``export_siglip`` (``SiglipVisionModel``) do the same for
the other converted kinds; ``export_weights(kind, params, cfg, out_dir)`` dispatches on the ``to-jax`` kind.
Every writer inverts its import table with ``flax_to_torch``, so torch -> JAX -> torch is bit-identical.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import ml_dtypes
import numpy as np

from agra_jax.config.errors import ConfigError
from agra_jax.convert import cosmos, target_encoders, wan_vae
from agra_jax.convert.keymaps import KeyMapError, _flatten, flax_to_torch
from agra_jax.models.target_encoder_config import TargetEncoderConfig, swiglu_hidden
from agra_jax.models.target_encoders import abstract_params as encoder_abstract_params
from agra_jax.models.vae import VAEConfig
from agra_jax.models.vae import abstract_params as vae_abstract_params
from agra_jax.models.video_dit_config import VideoDiTConfig

DTYPES = ("float32", "bfloat16")


def _cast(state: Mapping[str, np.ndarray], dtype: str) -> dict[str, np.ndarray]:
    if dtype not in DTYPES:
        raise ValueError(f"--dtype={dtype!r}: use one of {DTYPES}")

    target = np.float32 if dtype == "float32" else ml_dtypes.bfloat16
    return {k: np.ascontiguousarray(np.asarray(v, np.float32).astype(target)) for k, v in state.items()}


def check_params(params: Mapping[str, Any], abstract: Mapping[str, Any], what: str) -> None:
    """Raise :class:`KeyMapError` naming every leaf whose path or shape differs from the config's tree."""
    ours = {k: tuple(np.shape(v)) for k, v in _flatten(params).items()}
    want = {k: tuple(getattr(getattr(v, "value", v), "shape", ())) for k, v in _flatten(abstract).items()}
    problems = [f"missing {k}" for k in sorted(set(want) - set(ours))]
    problems += [f"unexpected {k}" for k in sorted(set(ours) - set(want))]
    problems += [
        f"{k}: shape {ours[k]} != config {want[k]}" for k in sorted(set(ours) & set(want)) if ours[k] != want[k]
    ]
    if problems:
        raise KeyMapError(f"{what} do not match their config ({len(problems)} problems): {problems[:8]}")


def save_safetensors(state: Mapping[str, np.ndarray], path: str, metadata: Mapping[str, str] | None = None) -> None:
    """Write numpy tensors (bf16 included) with torch-compatible dtypes."""
    import torch  # optional: only to write torch-compatible files
    from safetensors.torch import save_file  # needs torch: only to write torch-compatible files

    def to_torch(a: np.ndarray):
        if a.dtype.name == "bfloat16":
            return torch.from_numpy(a.view(np.int16).copy()).view(torch.bfloat16)
        return torch.from_numpy(np.ascontiguousarray(a))

    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    save_file({k: to_torch(v) for k, v in state.items()}, path, metadata=dict(metadata or {}))


def export_video_dit(
    params: Mapping[str, Any],
    cfg: VideoDiTConfig,
    out_dir: str,
    *,
    video_format: str = "diffusers",
    dtype: str = "float32",
) -> str:
    """Write the video DiT under ``out_dir``; returns the weights path."""
    if video_format not in cosmos.FORMATS:
        raise ValueError(f"--video-format={video_format!r}: use one of {cosmos.FORMATS}")
    check_params(params, cosmos.abstract_params(cfg), "video_dit params")
    state = _cast(flax_to_torch(params, cosmos.rules(video_format), source="video_dit params"), dtype)
    os.makedirs(out_dir, exist_ok=True)
    if video_format == "diffusers":
        config = cfg.to_diffusers() | {"_diffusers_version": "0.42.1"}
        with open(os.path.join(out_dir, "config.json"), "w") as fh:
            json.dump(config, fh, indent=2)
        path = os.path.join(out_dir, "diffusion_pytorch_model.safetensors")
    else:
        state = {"net." + k: v for k, v in state.items()}
        path = os.path.join(out_dir, "model.safetensors")
    save_safetensors(state, path, {"format": "pt"})
    return path


def _write_json(obj: Mapping[str, Any], path: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(obj, fh, indent=2)


def export_vae(params: Mapping[str, Any], cfg: VAEConfig, out_dir: str, *, dtype: str = "float32") -> str:
    """diffusers ``AutoencoderKLWan`` directory (``config.json`` + ``diffusion_pytorch_model.safetensors``)."""
    check_params(params, vae_abstract_params(cfg), "wan_vae params")
    state = _cast(flax_to_torch(params, wan_vae.rules(cfg, "diffusers"), source="wan_vae params"), dtype)
    _write_json(cfg.to_diffusers() | {"_diffusers_version": "0.42.1"}, os.path.join(out_dir, "config.json"))
    path = os.path.join(out_dir, "diffusion_pytorch_model.safetensors")
    save_safetensors(state, path, {"format": "pt"})
    return path


def dinov2_hf_config(cfg: TargetEncoderConfig) -> dict[str, Any]:
    """transformers ``Dinov2Config`` / ``Dinov2WithRegistersConfig`` dict for ``cfg`` (position grid as image_size)."""
    if cfg.ffn == "swiglu":  # transformers derives the SwiGLU width from mlp_ratio as DINOv2 does
        ratio = 4 if swiglu_hidden(cfg.hidden_size, 4) == cfg.mlp_dim else None
    else:
        ratio = cfg.mlp_dim // cfg.hidden_size if cfg.mlp_dim % cfg.hidden_size == 0 else cfg.mlp_dim / cfg.hidden_size
        ratio = ratio if int(cfg.hidden_size * ratio) == cfg.mlp_dim else None
    if ratio is None:
        raise ConfigError(f"TargetEncoderConfig.mlp_dim={cfg.mlp_dim} has no transformers mlp_ratio equivalent")
    registers = cfg.num_registers > 0
    out = {
        "model_type": "dinov2_with_registers" if registers else "dinov2",
        "architectures": ["Dinov2WithRegistersModel" if registers else "Dinov2Model"],
        "hidden_size": cfg.hidden_size,
        "num_hidden_layers": cfg.num_layers,
        "num_attention_heads": cfg.num_heads,
        "mlp_ratio": ratio,
        "hidden_act": "gelu",
        "layer_norm_eps": cfg.layer_norm_eps,
        "image_size": cfg.pos_grid * cfg.patch_size,
        "patch_size": cfg.patch_size,
        "num_channels": 3,
        "qkv_bias": True,
        "use_swiglu_ffn": cfg.ffn == "swiglu",
    }
    if registers:
        out["num_register_tokens"] = cfg.num_registers
    return out


def siglip_hf_config(cfg: TargetEncoderConfig) -> dict[str, Any]:
    """transformers ``SiglipVisionConfig`` dict for ``cfg``."""
    return {
        "model_type": "siglip_vision_model",
        "architectures": ["SiglipVisionModel"],
        "hidden_size": cfg.hidden_size,
        "intermediate_size": cfg.mlp_dim,
        "num_hidden_layers": cfg.num_layers,
        "num_attention_heads": cfg.num_heads,
        "num_channels": 3,
        "image_size": cfg.pos_grid * cfg.patch_size,
        "patch_size": cfg.patch_size,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": cfg.layer_norm_eps,
        "vision_use_head": cfg.use_head,
    }


def _export_encoder(params, cfg: TargetEncoderConfig, out_dir: str, dtype: str, family: str) -> str:
    if cfg.family != family:
        raise ConfigError(f"TargetEncoderConfig.family={cfg.family!r}: this writer exports {family!r} towers")
    if family == "dinov2":
        rules, config = target_encoders.DINOV2_RULES, dinov2_hf_config(cfg)
    else:
        rules, config = target_encoders.SIGLIP_RULES, siglip_hf_config(cfg)
    check_params(params, encoder_abstract_params(cfg), f"{family} params")
    state = _cast(flax_to_torch(params, rules, source=f"{family} params"), dtype)
    _write_json(config | {"torch_dtype": dtype}, os.path.join(out_dir, "config.json"))
    path = os.path.join(out_dir, "model.safetensors")
    save_safetensors(state, path, {"format": "pt"})
    return path


def export_dinov2(params: Mapping[str, Any], cfg: TargetEncoderConfig, out_dir: str, *, dtype: str = "float32"):
    """transformers DINOv2 directory with the hub file names (``attention.attention.query``, ``mlp.weights_in``)."""
    return _export_encoder(params, cfg, out_dir, dtype, "dinov2")


def export_siglip(params: Mapping[str, Any], cfg: TargetEncoderConfig, out_dir: str, *, dtype: str = "float32"):
    """transformers ``SiglipVisionModel`` directory (unprefixed file names, as transformers 5 writes them)."""
    return _export_encoder(params, cfg, out_dir, dtype, "siglip")


_CONFIGS = {
    "cosmos": VideoDiTConfig,
    "wan_vae": VAEConfig,
    "dinov2": TargetEncoderConfig,
    "siglip": TargetEncoderConfig,
}


def config_from_dict(kind: str, values: Mapping[str, Any]):
    """Rebuild a ``to-jax`` ``meta.json`` config (lists back to tuples)."""
    if kind not in _CONFIGS:
        raise ValueError(f"unknown weights kind {kind!r}; choose one of {sorted(_CONFIGS)}")
    klass = _CONFIGS[kind]
    try:
        return klass(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}).validate()
    except TypeError as err:
        raise ConfigError(f"{kind} config does not fit {klass.__name__}: {err}") from err


def export_weights(kind: str, params: Mapping[str, Any], cfg: Any, out_dir: str, *, dtype: str = "float32") -> str:
    """Write ``kind`` weights (``cosmos | wan_vae | dinov2 | siglip``) as their public PyTorch directory."""
    if not isinstance(cfg, _CONFIGS.get(kind, ())):
        cfg = config_from_dict(kind, cfg)
    writers = {"cosmos": export_video_dit, "wan_vae": export_vae, "dinov2": export_dinov2, "siglip": export_siglip}
    return writers[kind](params, cfg, out_dir, dtype=dtype)
