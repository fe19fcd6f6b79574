"""Wan2.1 VAE weights: diffusers ``AutoencoderKLWan`` and the original ``Wan2.1_VAE.pth`` (= Cosmos
``tokenizer.pth``) key formats <-> our Flax ``WanVAE`` tree.

One table serves both formats: each row is ``(diffusers key, original key, Flax path, transform)``.
The rows are generated from the config because the original decoder is one flat list
(``decoder.upsamples.{n}``) where diffusers nests ``up_blocks.{i}.resnets.{r}`` / ``upsamplers.0``;
for Wan2.1 the result is exactly diffusers' ``convert_wan_vae_to_diffusers``.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp

from agra_jax.config.errors import ConfigError
from agra_jax.convert.io import StateDict, read_config, read_state_dict
from agra_jax.convert.keymaps import CONV2D, CONV3D, IDENTITY, Rule, Transform, squeeze_trailing, torch_to_flax
from agra_jax.models.vae import VAEConfig, WanVAE, abstract_params

Row = tuple[str, str, str, Transform]
FORMATS = ("diffusers", "original")
GAMMA_3D = squeeze_trailing(3)  # WanRMS_norm(images=False): gamma (C, 1, 1, 1)
GAMMA_2D = squeeze_trailing(2)  # attention norm (images=True): gamma (C, 1, 1)


def _conv(diff: str, orig: str, flax: str, weight: Transform) -> list[Row]:
    return [
        (f"{diff}.weight", f"{orig}.weight", f"{flax}/kernel", weight),
        (f"{diff}.bias", f"{orig}.bias", f"{flax}/bias", IDENTITY),
    ]


def _resnet(diff: str, orig: str, flax: str, shortcut: bool) -> list[Row]:
    rows = [
        (f"{diff}.norm1.gamma", f"{orig}.residual.0.gamma", f"{flax}/norm1/gamma", GAMMA_3D),
        *_conv(f"{diff}.conv1", f"{orig}.residual.2", f"{flax}/conv1", CONV3D),
        (f"{diff}.norm2.gamma", f"{orig}.residual.3.gamma", f"{flax}/norm2/gamma", GAMMA_3D),
        *_conv(f"{diff}.conv2", f"{orig}.residual.6", f"{flax}/conv2", CONV3D),
    ]
    if shortcut:
        rows += _conv(f"{diff}.conv_shortcut", f"{orig}.shortcut", f"{flax}/conv_shortcut", CONV3D)
    return rows


def _resample(diff: str, orig: str, flax: str, temporal: bool) -> list[Row]:
    rows = _conv(f"{diff}.resample.1", f"{orig}.resample.1", f"{flax}/resample", CONV2D)
    if temporal:
        rows += _conv(f"{diff}.time_conv", f"{orig}.time_conv", f"{flax}/time_conv", CONV3D)
    return rows


def _mid(part: str) -> list[Row]:
    d, o, f = f"{part}.mid_block", f"{part}.middle", f"{part}/mid_block"
    return [
        *_resnet(f"{d}.resnets.0", f"{o}.0", f"{f}/resnets_0", False),
        (f"{d}.attentions.0.norm.gamma", f"{o}.1.norm.gamma", f"{f}/attentions_0/norm/gamma", GAMMA_2D),
        *_conv(f"{d}.attentions.0.to_qkv", f"{o}.1.to_qkv", f"{f}/attentions_0/to_qkv", CONV2D),
        *_conv(f"{d}.attentions.0.proj", f"{o}.1.proj", f"{f}/attentions_0/proj", CONV2D),
        *_resnet(f"{d}.resnets.1", f"{o}.2", f"{f}/resnets_1", False),
    ]


def table(cfg: VAEConfig) -> list[Row]:
    """Every parameter of ``WanVAE(cfg)`` as (diffusers key, original key, Flax path, transform)."""
    stages = [cfg.base_dim * m for m in cfg.dim_mult]
    last = len(stages) - 1
    rows = _conv("encoder.conv_in", "encoder.conv1", "encoder/conv_in", CONV3D)
    index, width = 0, cfg.base_dim
    for i, out_dim in enumerate(stages):
        for _ in range(cfg.num_res_blocks):
            key = f"encoder.down_blocks.{index}", f"encoder.downsamples.{index}", f"encoder/down_blocks_{index}"
            rows += _resnet(*key, shortcut=width != out_dim)
            index, width = index + 1, out_dim
        if i != last:
            key = f"encoder.down_blocks.{index}", f"encoder.downsamples.{index}", f"encoder/down_blocks_{index}"
            rows += _resample(*key, temporal=cfg.temporal_downsample[i])
            index += 1
    rows += _mid("encoder")
    rows += [("encoder.norm_out.gamma", "encoder.head.0.gamma", "encoder/norm_out/gamma", GAMMA_3D)]
    rows += _conv("encoder.conv_out", "encoder.head.2", "encoder/conv_out", CONV3D)
    rows += _conv("quant_conv", "conv1", "quant_conv", CONV3D)
    rows += _conv("post_quant_conv", "conv2", "post_quant_conv", CONV3D)

    rows += _conv("decoder.conv_in", "decoder.conv1", "decoder/conv_in", CONV3D)
    rows += _mid("decoder")
    temporal_up = tuple(cfg.temporal_downsample)[::-1]
    flat, width = 0, stages[-1]
    for i, out_dim in enumerate(stages[::-1]):
        for r in range(cfg.num_res_blocks + 1):
            key = (
                f"decoder.up_blocks.{i}.resnets.{r}",
                f"decoder.upsamples.{flat}",
                f"decoder/up_blocks_{i}/resnets_{r}",
            )
            rows += _resnet(*key, shortcut=width != out_dim)
            flat, width = flat + 1, out_dim
        if i != last:
            key = (
                f"decoder.up_blocks.{i}.upsamplers.0",
                f"decoder.upsamples.{flat}",
                f"decoder/up_blocks_{i}/upsamplers_0",
            )
            rows += _resample(*key, temporal=temporal_up[i])
            flat, width = flat + 1, out_dim // 2
    rows += [("decoder.norm_out.gamma", "decoder.head.0.gamma", "decoder/norm_out/gamma", GAMMA_3D)]
    rows += _conv("decoder.conv_out", "decoder.head.2", "decoder/conv_out", CONV3D)
    return rows


def rules(cfg: VAEConfig, fmt: str) -> list[Rule]:
    if fmt not in FORMATS:
        raise ValueError(f"Wan VAE key format {fmt!r} unknown; choose one of {FORMATS}")
    column = FORMATS.index(fmt)
    return [Rule(row[column], row[2], row[3]) for row in table(cfg)]


def detect_format(state_dict: StateDict, source: str = "state dict") -> str:
    keys = set(state_dict)
    if "encoder.conv_in.weight" in keys:
        return "diffusers"
    if "encoder.conv1.weight" in keys:
        return "original"
    raise ValueError(
        f"{source}: neither a diffusers AutoencoderKLWan (encoder.conv_in.*) nor an original "
        "Wan2.1_VAE (encoder.conv1.*) state dict"
    )


def infer_config(state_dict: StateDict, fmt: str, source: str = "state dict", **overrides) -> VAEConfig:
    """Read the architecture off the encoder's flat block list (for files without a config.json)."""
    prefix, conv1 = ("encoder.down_blocks", "conv1") if fmt == "diffusers" else ("encoder.downsamples", "residual.2")
    first = "encoder.conv_in.weight" if fmt == "diffusers" else "encoder.conv1.weight"
    post = "post_quant_conv.weight" if fmt == "diffusers" else "conv2.weight"
    for key in (first, post):
        if key not in state_dict:
            raise ValueError(f"{source}: cannot infer the VAE config, key {key!r} missing")
    base_dim = state_dict[first].shape[0]
    indices = sorted({int(m.group(1)) for k in state_dict if (m := re.match(rf"^{re.escape(prefix)}\.(\d+)\.", k))})
    stages: list[list[int]] = [[]]
    temporal: list[bool] = []
    for j in indices:
        block = f"{prefix}.{j}"
        if f"{block}.{conv1}.weight" in state_dict:
            stages[-1].append(state_dict[f"{block}.{conv1}.weight"].shape[0])
        elif f"{block}.resample.1.weight" in state_dict:
            temporal.append(f"{block}.time_conv.weight" in state_dict)
            stages.append([])
        else:
            raise ValueError(f"{source}: cannot infer the VAE config, {block}.* is neither a resnet nor a resample")
    counts = {len(s) for s in stages}
    if len(counts) != 1 or not stages[0] or any(len(set(s)) != 1 for s in stages):
        raise ValueError(f"{source}: encoder blocks have an irregular layout {stages}; not a Wan2.1 VAE")
    kwargs = dict(
        base_dim=base_dim,
        z_dim=state_dict[post].shape[0],
        dim_mult=tuple(s[0] // base_dim for s in stages),
        num_res_blocks=counts.pop(),
        temporal_downsample=tuple(temporal),
    )
    kwargs.update(overrides)
    return VAEConfig().replace(**kwargs)


def load_wan_vae(path: str, **overrides) -> tuple[WanVAE, dict]:
    """Load a diffusers ``AutoencoderKLWan`` directory / safetensors file or an original ``Wan2.1_VAE.pth``.

    ``overrides`` set :class:`VAEConfig` fields (``param_dtype`` / ``dtype``: bf16 by default).
    Strict: every key used, every parameter filled, shapes checked (``KeyMapError`` otherwise).
    """
    state = read_state_dict(path, weights_name="diffusion_pytorch_model")
    fmt = detect_format(state, source=path)
    config_json = read_config(path)
    try:
        if fmt == "diffusers" and config_json.get("_class_name") == "AutoencoderKLWan":
            cfg = VAEConfig.from_diffusers(config_json, **overrides)
        else:
            cfg = infer_config(state, fmt, source=path, **overrides)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from err
    params = torch_to_flax(state, rules(cfg, fmt), abstract_params(cfg), source=path)
    return WanVAE(cfg), {"params": jax.tree_util.tree_map(jnp.asarray, params)}
