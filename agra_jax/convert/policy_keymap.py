"""Key map between the PyTorch reference policy (``agra_jax.torch_ref.WorldActionModel`` state dict)
and the JAX parameter dict ``{"video_dit", "bridge", "action_dit", "agra_projector"}``.

One declarative :class:`~agra_jax.convert.keymaps.Rule` table serves both directions
(``torch_to_flax`` for import, ``flax_to_torch`` for export). The video DiT reuses the Cosmos
diffusers table under the ``video_dit.`` prefix. Torch ``{j}`` / ``{i}`` / ``{k}`` indices that the
Flax path lacks are the stacked ``nn.scan`` / ``nn.vmap`` axes.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from agra_jax.convert import cosmos
from agra_jax.convert.keymaps import IDENTITY, LINEAR, Rule, flax_to_torch, torch_to_flax
from agra_jax.models.wam import abstract_params
from agra_jax.models.wam_config import WAMConfig


def _linear(torch_prefix: str, jax_prefix: str) -> list[Rule]:
    return [
        Rule(f"{torch_prefix}.weight", f"{jax_prefix}/kernel", LINEAR),
        Rule(f"{torch_prefix}.bias", f"{jax_prefix}/bias", IDENTITY),
    ]


def _embodiment(torch_prefix: str, jax_prefix: str) -> list[Rule]:
    return [Rule(f"{torch_prefix}.W", f"{jax_prefix}/kernel"), Rule(f"{torch_prefix}.b", f"{jax_prefix}/bias")]


def action_dit_rules(prefix: str = "action_dit") -> list[Rule]:
    t, j = prefix + ".", prefix + "/"
    tb, jb = t + "transformer_blocks.{blk}.", j + "blocks/block/"
    rules: list[Rule] = []
    for enc, layers in (("state_encoder", ("layer1", "layer2")), ("action_decoder", ("layer1", "layer2"))):
        for layer in layers:
            rules += _embodiment(f"{t}{enc}.{layer}", f"{j}{enc}/{layer}")
    for w in ("W1", "W2", "W3"):
        rules += _embodiment(f"{t}action_encoder.{w}", f"{j}action_encoder/{w}")
    rules += [
        Rule(f"{t}position_embedding.weight", f"{j}position_embedding"),
        Rule(f"{t}future_tokens.weight", f"{j}future_tokens"),
    ]
    rules += _linear(f"{t}timestep_encoder.timestep_embedder.linear_1", f"{j}timestep_linear_1")
    rules += _linear(f"{t}timestep_encoder.timestep_embedder.linear_2", f"{j}timestep_linear_2")
    for n in ("norm1", "norm2"):
        rules += _linear(f"{tb}{n}.linear", f"{jb}{n}/linear")
    for p in ("q", "k", "v"):
        rules += _linear(f"{tb}attn1.to_{p}", f"{jb}attn1/to_{p}")
    rules += _linear(f"{tb}attn1.to_out.0", f"{jb}attn1/to_out")
    rules += _linear(f"{tb}attn2.to_q", f"{jb}attn2/to_q")
    rules += _linear(f"{tb}attn2.to_out.0", f"{jb}attn2/to_out")
    for p in ("k", "v"):
        rules += _linear(f"{tb}attn2.to_{p}", f"{j}cross_kv/to_{p}")
    rules += _linear(f"{tb}ff.net.0.proj", f"{jb}ff/proj_in")
    rules += _linear(f"{tb}ff.net.2", f"{jb}ff/proj_out")
    rules += _linear(f"{t}proj_out_1", f"{j}proj_out_1")
    rules += _linear(f"{t}proj_out_2", f"{j}proj_out_2")
    return rules


def bridge_rules(shared: bool, prefix: str = "bridge") -> list[Rule]:
    t = f"{prefix}.proj." if shared else f"{prefix}.projs.{{tap}}."
    j = f"{prefix}/proj/"
    tb, jb = t + "transformer_blocks.{layer}.", j + "blocks/block/"
    rules = [Rule(f"{t}norm.weight", f"{j}norm/scale"), Rule(f"{t}norm.bias", f"{j}norm/bias")]
    for n in ("norm1", "norm3"):
        rules += [Rule(f"{tb}{n}.weight", f"{jb}{n}/scale"), Rule(f"{tb}{n}.bias", f"{jb}{n}/bias")]
    for p in ("q", "k", "v"):
        rules += _linear(f"{tb}attn1.to_{p}", f"{jb}to_{p}")
    rules += _linear(f"{tb}attn1.to_out.0", f"{jb}to_out")
    rules += _linear(f"{tb}ff.net.0.proj", f"{jb}proj_in")
    rules += _linear(f"{tb}ff.net.2", f"{jb}proj_out")
    return rules


def projector_rules(prefix: str = "agra_projector") -> list[Rule]:
    rules: list[Rule] = []
    for idx, name in ((0, "linear_1"), (2, "linear_2"), (4, "linear_3")):
        rules += _linear(f"{prefix}.projectors.{{k}}.{idx}", f"{prefix}/mlp/{name}")
    return rules


def video_rules(prefix: str = "video_dit") -> list[Rule]:
    return [Rule(f"{prefix}.{r.torch}", f"{prefix}/{r.jax}", r.transform) for r in cosmos.rules("diffusers")]


def rules(cfg: WAMConfig) -> list[Rule]:
    """The full table for ``cfg`` (the bridge's shared / per-tap layout changes its keys)."""
    per_tap = cfg.bridge.per_tap(cfg.video.num_layers, cfg.action.num_blocks)
    table = video_rules() + bridge_rules(shared=not per_tap) + action_dit_rules()
    return table + (projector_rules() if cfg.agra else [])


def torch_to_params(state_dict: Mapping[str, Any], cfg: WAMConfig, *, source: str = "policy state dict") -> dict:
    """Strict import of a torch-reference state dict into the JAX parameter dict (numpy leaves)."""
    state = {k: np.asarray(v.detach().cpu().numpy() if hasattr(v, "detach") else v) for k, v in state_dict.items()}
    return torch_to_flax(state, rules(cfg), abstract_params(cfg), source=source)


def params_to_torch(params: Mapping[str, Any], cfg: WAMConfig) -> dict[str, np.ndarray]:
    """Exact inverse of :func:`torch_to_params` (numpy arrays keyed like the torch state dict)."""
    return flax_to_torch(params, rules(cfg))
