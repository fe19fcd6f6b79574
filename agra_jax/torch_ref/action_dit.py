"""PyTorch reference of the action DiT, built from diffusers ``Attention`` / ``FeedForward`` /
``Timesteps`` / ``TimestepEmbedding`` as GR00T builds its head; twin of
``agra_jax.models.action_dit.ActionDiT`` (see there for the token layout and block equations).

State-dict names follow GR00T N1.5 (``state_encoder.layer1.W``, ``action_encoder.W2.W``,
``transformer_blocks.{j}.attn2.to_k.weight``, ``timestep_encoder.timestep_embedder.linear_1``, ...);
``agra_jax.convert.policy_keymap`` maps them to the Flax tree exactly.

Shapes: ``state [B, max_state_dim]``, ``noisy_actions [B, K, max_action_dim]``, ``tau [B]`` in [0, 1]
(1 = noise), ``embodiment_id long [B]``, ``guidance [N, B, Nv, cross_attention_dim]``.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from diffusers.models.attention import FeedForward
from diffusers.models.attention_processor import Attention
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from torch import nn

from agra_jax.models.wam_config import ActionDiTConfig


def tau_bucket(tau: torch.Tensor, num_buckets: int = 1000) -> torch.Tensor:
    """``min(floor(tau * num_buckets), num_buckets - 1)`` as int64 (the JAX ``flow.tau_bucket``)."""
    return torch.floor(tau.float() * num_buckets).clamp(0, num_buckets - 1).long()


class CategorySpecificLinear(nn.Module):
    """GR00T's per-embodiment linear: ``x @ W[id] + b[id]``, ``W [E, in, out]``, ``b [E, out]``."""

    def __init__(self, num_categories: int, input_dim: int, hidden_dim: int):
        super().__init__()
        # N(0, 1/in) as the JAX twin (GR00T's fixed 0.02 starves small widths; see EmbodimentLinear).
        self.W = nn.Parameter(torch.randn(num_categories, input_dim, hidden_dim) / math.sqrt(input_dim))
        self.b = nn.Parameter(torch.zeros(num_categories, hidden_dim))

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        return torch.bmm(x, self.W[cat_ids]) + self.b[cat_ids].unsqueeze(1)


class CategorySpecificMLP(nn.Module):
    def __init__(self, num_categories: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer1 = CategorySpecificLinear(num_categories, input_dim, hidden_dim)
        self.layer2 = CategorySpecificLinear(num_categories, hidden_dim, output_dim)

    def forward(self, x: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        return self.layer2(F.relu(self.layer1(x, cat_ids)), cat_ids)


def sinusoid(t: torch.Tensor, dim: int) -> torch.Tensor:
    """GR00T ``SinusoidalPositionalEncoding``: ``[sin, cos]`` of ``t * exp(-ln(1e4) i / (dim/2))``; ``t [B]``."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    angles = t.float()[:, None] * freqs
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class MultiEmbodimentActionEncoder(nn.Module):
    def __init__(self, action_dim: int, hidden_size: int, num_embodiments: int):
        super().__init__()
        self.W1 = CategorySpecificLinear(num_embodiments, action_dim, hidden_size)
        self.W2 = CategorySpecificLinear(num_embodiments, 2 * hidden_size, hidden_size)
        self.W3 = CategorySpecificLinear(num_embodiments, hidden_size, hidden_size)
        self.hidden_size = hidden_size

    def forward(self, actions: torch.Tensor, bucket: torch.Tensor, cat_ids: torch.Tensor) -> torch.Tensor:
        a = self.W1(actions, cat_ids)
        tau = sinusoid(bucket, self.hidden_size)[:, None, :].expand_as(a).to(a.dtype)
        x = F.silu(self.W2(torch.cat([a, tau], dim=-1), cat_ids))
        return self.W3(x, cat_ids)


class TimestepEncoder(nn.Module):
    def __init__(self, channels: int, dim: int):
        super().__init__()
        self.time_proj = Timesteps(num_channels=channels, flip_sin_to_cos=True, downscale_freq_shift=1)
        self.timestep_embedder = TimestepEmbedding(in_channels=channels, time_embed_dim=dim)

    def forward(self, bucket: torch.Tensor) -> torch.Tensor:
        return self.timestep_embedder(self.time_proj(bucket).float())


class AdaLayerNorm(nn.Module):
    """GR00T's ``AdaLayerNorm``: ``LN(x)(1 + scale) + shift``, ``[scale, shift] = linear(SiLU(temb))``."""

    def __init__(self, dim: int, eps: float):
        super().__init__()
        self.linear = nn.Linear(dim, 2 * dim)
        self.norm = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        scale, shift = self.linear(F.silu(temb)).chunk(2, dim=-1)
        return self.norm(x) * (1 + scale[:, None]) + shift[:, None]


def attend(attn: Attention, x: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Cross-attention of ``x`` against precomputed ``k, v [B, H, Nv, Dh]`` with ``attn``'s weights."""
    b, n, _ = x.shape
    q = attn.to_q(x).view(b, n, attn.heads, -1).transpose(1, 2)
    out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(b, n, -1)
    return attn.to_out[1](attn.to_out[0](out))


class ActionDiTBlock(nn.Module):
    """``x += attn1(norm1(x))``; ``x += attn2(norm2(x), G_j)``; ``x += ff(norm3(x))``."""

    def __init__(self, cfg: ActionDiTConfig):
        super().__init__()
        d = cfg.hidden_size
        self.norm1 = AdaLayerNorm(d, cfg.norm_eps)
        self.attn1 = Attention(query_dim=d, heads=cfg.num_heads, dim_head=cfg.head_dim, bias=True, out_bias=True)
        self.norm2 = AdaLayerNorm(d, cfg.norm_eps)
        self.attn2 = Attention(
            query_dim=d,
            cross_attention_dim=cfg.cross_attention_dim,
            heads=cfg.num_heads,
            dim_head=cfg.head_dim,
            bias=True,
            out_bias=True,
        )
        self.norm3 = nn.LayerNorm(d, eps=cfg.norm_eps, elementwise_affine=False)
        self.ff = FeedForward(d, mult=cfg.ff_mult, activation_fn="gelu-approximate", bias=True)

    def guidance_kv(self, guidance: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, _ = guidance.shape
        h = self.attn2.heads
        k = self.attn2.to_k(guidance).view(b, n, h, -1).transpose(1, 2)
        v = self.attn2.to_v(guidance).view(b, n, h, -1).transpose(1, 2)
        return k, v

    def forward(self, x: torch.Tensor, temb: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x = x + self.attn1(self.norm1(x, temb))
        x = x + attend(self.attn2, self.norm2(x, temb), *kv)
        return x + self.ff(self.norm3(x))


class ActionDiT(nn.Module):
    """The action head: encoders, ``num_blocks`` DiT blocks, adaLN output layer, decoder."""

    def __init__(self, cfg: ActionDiTConfig):
        super().__init__()
        self.cfg = cfg = cfg.validate()
        d, e = cfg.hidden_size, cfg.num_embodiments
        self.state_encoder = CategorySpecificMLP(e, cfg.max_state_dim, cfg.state_hidden, d)
        self.action_encoder = MultiEmbodimentActionEncoder(cfg.max_action_dim, d, e)
        self.action_decoder = CategorySpecificMLP(e, cfg.output_dim, cfg.decoder_hidden, cfg.max_action_dim)
        self.position_embedding = nn.Embedding(cfg.max_seq_len, d)
        nn.init.normal_(self.position_embedding.weight, std=0.02)
        if cfg.num_future_tokens:
            self.future_tokens = nn.Embedding(cfg.num_future_tokens, d)
            nn.init.normal_(self.future_tokens.weight, std=0.02)
        self.timestep_encoder = TimestepEncoder(cfg.timestep_channels, d)
        self.transformer_blocks = nn.ModuleList(ActionDiTBlock(cfg) for _ in range(cfg.num_blocks))
        self.norm_out = nn.LayerNorm(d, eps=cfg.out_norm_eps, elementwise_affine=False)
        self.proj_out_1 = nn.Linear(d, 2 * d)
        self.proj_out_2 = nn.Linear(d, cfg.output_dim)

    def guidance_kv(self, guidance: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per-block cross-attention K/V (reused across the Euler steps)."""
        if guidance.shape[0] != self.cfg.num_blocks:
            raise ValueError(f"guidance needs one slice per block ({self.cfg.num_blocks}), got {tuple(guidance.shape)}")
        return [blk.guidance_kv(g) for blk, g in zip(self.transformer_blocks, guidance, strict=True)]

    def velocity(self, kv, state, noisy_actions, tau, embodiment_id) -> torch.Tensor:
        cfg = self.cfg
        b, k, _ = noisy_actions.shape
        bucket = tau_bucket(tau, cfg.num_buckets)
        eid = embodiment_id.long()
        state_tok = self.state_encoder(state[:, None, :].float(), eid)
        action_tok = self.action_encoder(noisy_actions.float(), bucket, eid) + self.position_embedding.weight[:k]
        parts = [state_tok]
        if cfg.num_future_tokens:
            parts.append(self.future_tokens.weight[None].expand(b, -1, -1))
        x = torch.cat([*parts, action_tok], dim=1)
        temb = self.timestep_encoder(bucket)
        for blk, blk_kv in zip(self.transformer_blocks, kv, strict=True):
            x = blk(x, temb, blk_kv)
        shift, scale = self.proj_out_1(F.silu(temb)).chunk(2, dim=-1)
        y = self.proj_out_2(self.norm_out(x) * (1 + scale[:, None]) + shift[:, None])
        return self.action_decoder(y[:, -k:], eid)

    def forward(self, guidance, state, noisy_actions, tau, embodiment_id) -> torch.Tensor:
        return self.velocity(self.guidance_kv(guidance), state, noisy_actions, tau, embodiment_id)
