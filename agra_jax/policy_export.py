"""A training checkpoint -> the PyTorch policy directory that ``agra_jax.torch_ref.policy.load_policy`` reads.

``export_policy(checkpoint, out_dir, dtype=, video_format=)`` writes::

    out_dir/video_dit/   diffusers CosmosTransformer3DModel (config.json + safetensors) or NVIDIA net.* keys
    out_dir/vae/         diffusers AutoencoderKLWan: the frozen VAE the JAX policy encodes with
    out_dir/policy/      model.safetensors   bridge + action DiT + AGRA projector (agra_jax.torch_ref names)
                         text_table.safetensors   "text_table" [N_instr, L, D] (row = instruction id)
                         config.json   {"format", "wam_config", "assets", "text", "dtype", "video_format", ...}
                         training_config.json   the resolved training config of the run

Works from checkpoints written by sharded multi-device / multi-process runs: the parameters are
restored host-local on one device (``restore_params``). Every tensor goes through the same rule tables as
import, and the parameter tree is checked against the saved config before anything is written.
"""

from __future__ import annotations

import json
import os
from typing import Any

import jax
import numpy as np

from agra_jax.config.errors import ConfigError, MissingPathError
from agra_jax.convert import cosmos
from agra_jax.convert.export import DTYPES, _cast, check_params, export_vae, export_video_dit, save_safetensors
from agra_jax.convert.policy_keymap import params_to_torch
from agra_jax.models.wam import abstract_params
from agra_jax.policy import resolve_checkpoint, restore_policy_inputs

POLICY_FORMAT = "agra_jax.torch_policy/1"
REQUIRED_ITEMS = ("params", "config", "stats")


def _check_items(step_dir: str) -> None:
    missing = [item for item in REQUIRED_ITEMS if not os.path.isdir(os.path.join(step_dir, item))]
    if missing:
        raise MissingPathError(
            f"--checkpoint: checkpoint {step_dir} lacks item(s) {missing}; a policy export needs "
            f"{list(REQUIRED_ITEMS)} (written by agra_jax.training.checkpoints.Checkpointer.save)"
        )


def load_checkpoint(checkpoint: str) -> dict[str, Any]:
    """Everything the policy needs from a checkpoint, validated (:func:`agra_jax.policy.restore_policy_inputs`),
    as numpy: params, configs, assets, VAE, text table."""
    if os.path.isdir(checkpoint) and not os.path.isdir(os.path.join(checkpoint, "params")):
        if any(os.path.isdir(os.path.join(checkpoint, i)) for i in ("config", "stats", "state")):
            _check_items(checkpoint)  # a step directory missing its params item
    step_dir = resolve_checkpoint(checkpoint)
    _check_items(step_dir)
    ck = restore_policy_inputs(step_dir)
    ck["params"] = jax.tree_util.tree_map(np.asarray, ck["params"])
    check_params(ck["params"], abstract_params(ck["cfg"]), f"{step_dir}/params (vs. the saved config's model)")
    ck["vae_params"] = jax.tree_util.tree_map(np.asarray, ck["vae_params"])
    ck["text_table"] = np.asarray(ck["text_table"], np.float32)
    return ck


def _check_options(dtype: str, video_format: str) -> None:
    if dtype not in DTYPES:
        raise ConfigError(f"--dtype={dtype!r}: use one of {DTYPES}")
    if video_format not in cosmos.FORMATS:
        raise ConfigError(f"--video-format={video_format!r}: use one of {cosmos.FORMATS}")


def export_policy(
    checkpoint: str, out_dir: str, *, dtype: str = "float32", video_format: str = "diffusers"
) -> dict[str, str]:
    """Write ``out_dir/{video_dit,vae,policy}`` for a checkpoint (see the module docstring)."""
    _check_options(dtype, video_format)  # before the (slow) restore
    return write_policy(load_checkpoint(checkpoint), out_dir, dtype=dtype, video_format=video_format)


def write_policy(
    ck: dict[str, Any], out_dir: str, *, dtype: str = "float32", video_format: str = "diffusers"
) -> dict[str, str]:
    """Write a :func:`load_checkpoint` result; returns the three directories."""
    _check_options(dtype, video_format)
    cfg, params = ck["cfg"], ck["params"]
    dirs = {name: os.path.join(os.path.abspath(out_dir), name) for name in ("video_dit", "vae", "policy")}
    export_video_dit(params["video_dit"], cfg.video, dirs["video_dit"], video_format=video_format, dtype=dtype)
    export_vae(ck["vae_params"], ck["vae_cfg"], dirs["vae"], dtype=dtype)

    head = {k: v for k, v in params.items() if k != "video_dit"}
    state = _cast(params_to_torch(head, cfg), dtype)
    save_safetensors(state, os.path.join(dirs["policy"], "model.safetensors"), {"format": "pt"})
    table = _cast({"text_table": ck["text_table"]}, dtype)
    save_safetensors(table, os.path.join(dirs["policy"], "text_table.safetensors"), {"format": "pt"})
    text = ck["config"].text
    meta = {
        "format": POLICY_FORMAT,
        "wam_config": cfg.to_dict(),
        "assets": ck["assets"],
        "text": {"kind": text.kind, "max_tokens": int(text.max_tokens), "dim": int(text.dim)},
        "dtype": dtype,
        "video_format": video_format,
        "source_checkpoint": ck["step_dir"],
    }
    with open(os.path.join(dirs["policy"], "config.json"), "w") as fh:
        json.dump(meta, fh, indent=2)
    with open(os.path.join(dirs["policy"], "training_config.json"), "w") as fh:
        json.dump(ck["config_json"], fh, indent=2)
    return dirs
