"""PyTorch reference of the multi-layer bridge (``Proj_j`` = LayerNorm + self-attention transformer,
GR00T's ``vlln`` + ``vl_self_attention``), twin of ``agra_jax.models.bridge.Bridge``.

``Bridge(cfg, num_blocks)(hidden)`` with ``hidden [S, B, Nv, D]`` (``S = len(cfg.taps)``, or ``num_blocks``
for Eq. l_j; ``S`` divides ``num_blocks``) returns ``G [num_blocks, B, Nv, D]``, block ``j`` fed by tap
``j S // num_blocks``.
Keys: ``proj.*`` (shared, or one tap) or ``projs.{j}.*`` (one ``Proj_j`` per tap).
"""

from __future__ import annotations

import torch
from diffusers.models.attention import FeedForward
from diffusers.models.attention_processor import Attention
from torch import nn

from agra_jax.models.wam_config import BridgeConfig


class BridgeBlock(nn.Module):
    """Pre-norm block: ``x += attn1(norm1(x))``, ``x += ff(norm3(x))`` (affine LayerNorms, GELU-tanh)."""

    def __init__(self, cfg: BridgeConfig):
        super().__init__()
        d = cfg.width
        self.norm1 = nn.LayerNorm(d, eps=cfg.norm_eps)
        self.attn1 = Attention(query_dim=d, heads=cfg.num_heads, dim_head=cfg.head_dim, bias=True, out_bias=True)
        self.norm3 = nn.LayerNorm(d, eps=cfg.norm_eps)
        self.ff = FeedForward(d, mult=cfg.ff_mult, activation_fn="gelu-approximate", bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn1(self.norm1(x))
        return x + self.ff(self.norm3(x))


class Proj(nn.Module):
    def __init__(self, cfg: BridgeConfig):
        super().__init__()
        self.norm = nn.LayerNorm(cfg.width, eps=cfg.norm_eps)
        self.transformer_blocks = nn.ModuleList(BridgeBlock(cfg) for _ in range(cfg.num_layers))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.norm(x)
        for blk in self.transformer_blocks:
            x = blk(x)
        return x


class Bridge(nn.Module):
    def __init__(self, cfg: BridgeConfig, num_blocks: int):
        super().__init__()
        self.cfg = cfg = cfg.validate()
        num_taps = num_blocks if cfg.taps is None else len(cfg.taps)
        if num_blocks % num_taps:
            raise ValueError(f"bridge: {num_taps} taps must divide the {num_blocks} action blocks")
        self.num_blocks = num_blocks
        self.num_sources = num_taps
        if cfg.shared or self.num_sources == 1:
            self.proj = Proj(cfg)
        else:
            self.projs = nn.ModuleList(Proj(cfg) for _ in range(self.num_sources))

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        s, b, n, d = hidden.shape
        if s != self.num_sources:
            raise ValueError(f"bridge expects {self.num_sources} source layers, got {s}")
        if hasattr(self, "proj"):
            g = self.proj(hidden.reshape(s * b, n, d)).reshape(s, b, n, d)
        else:
            g = torch.stack([p(h) for p, h in zip(self.projs, hidden, strict=True)])
        return g if s == self.num_blocks else g.repeat_interleave(self.num_blocks // s, dim=0)
