"""JAX parameters -> PyTorch files (safetensors + config.json), by the same key tables as import.

``export_video_dit(params, cfg, out_dir, video_format="diffusers"|"nvidia", dtype="float32"|"bfloat16")``
writes ``config.json`` + ``diffusion_pytorch_model.safetensors`` that
``diffusers.CosmosTransformer3DModel.from_pretrained(out_dir)`` loads with no missing or unexpected
keys, or NVIDIA's ``net.``-prefixed keys (``model.safetensors``) for their tooling.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from agra_jax.convert import cosmos
from agra_jax.convert.keymaps import flax_to_torch
from agra_jax.models.video_dit_config import VideoDiTConfig

DTYPES = ("float32", "bfloat16")


def _cast(state: Mapping[str, np.ndarray], dtype: str) -> dict[str, np.ndarray]:
    if dtype not in DTYPES:
        raise ValueError(f"--dtype={dtype!r}: use one of {DTYPES}")
    import ml_dtypes

    target = np.float32 if dtype == "float32" else ml_dtypes.bfloat16
    return {k: np.ascontiguousarray(np.asarray(v, np.float32).astype(target)) for k, v in state.items()}


def save_safetensors(state: Mapping[str, np.ndarray], path: str, metadata: Mapping[str, str] | None = None) -> None:
    """Write numpy tensors (bf16 included) with torch-compatible dtypes."""
    import torch
    from safetensors.torch import save_file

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
