"""Analytic model FLOPs (a multiply-add counts 2) for MFU.

Only matrix products are counted (projections, attention scores and values, MLPs, adaLN); norms,
softmax and elementwise work are ignored, as in the usual MFU convention. Training costs 3x the
forward for parts that receive gradients (forward + 2x backward) and 1x for frozen forward-only
parts. Rematerialisation is not counted (it is hardware FLOPs, not model FLOPs).
"""

from __future__ import annotations

from agra_jax.models.video_dit_config import VideoDiTConfig


def linear(n: int, d_in: int, d_out: int) -> float:
    return 2.0 * n * d_in * d_out


def attention_core(n_q: int, n_kv: int, width: int) -> float:
    """``softmax(QK^T) V`` for ``width`` = heads * head_dim."""
    return 2.0 * 2.0 * n_q * n_kv * width


def transformer_layer(n: int, d: int, mlp: int, *, n_ctx: int = 0, d_ctx: int = 0, self_attn: bool = True) -> float:
    """One pre-norm block: [self-attention] + [cross-attention to ``n_ctx`` tokens of width ``d_ctx``] + MLP."""
    flops = 2 * linear(n, d, mlp)
    if self_attn:
        flops += 4 * linear(n, d, d) + attention_core(n, n, d)
    if n_ctx:
        flops += 2 * linear(n, d, d) + 2 * linear(n_ctx, d_ctx, d) + attention_core(n, n_ctx, d)
    return flops


def video_dit_forward(cfg: VideoDiTConfig, latent_shape: tuple[int, int, int], text_len: int) -> float:
    """Forward FLOPs of one sample: latent grid ``(T, H, W)`` in latent pixels, ``text_len`` tokens."""
    t, h, w = latent_shape
    pt, ph, pw = cfg.patch_size
    frames = t // pt
    n = frames * (h // ph) * (w // pw)
    d = cfg.hidden_size
    mlp = int(d * cfg.mlp_ratio)
    r = cfg.adaln_lora_dim
    layer = transformer_layer(n, d, mlp, n_ctx=text_len, d_ctx=cfg.text_dim)
    adaln = 3 * (linear(frames, d, r) + linear(frames, r, 3 * d))
    flops = cfg.num_layers * (layer + adaln)
    flops += linear(n, cfg.patch_in_features, d)  # patch embedding
    flops += linear(frames, d, d) + linear(frames, d, 3 * d)  # time embedding
    flops += linear(frames, d, r) + linear(frames, r, 2 * d) + linear(n, d, pt * ph * pw * cfg.out_channels)
    if cfg.use_crossattn_projection:
        flops += linear(text_len, cfg.text_in_dim, cfg.text_dim)
    return flops
