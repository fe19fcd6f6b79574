"""Cosmos-Predict2.5 video DiT in Flax Linen (channels-last), numerically equal to diffusers'
``CosmosTransformer3DModel`` and NVIDIA's ``MinimalV1LVGDiT``.

Public forward::

    velocity = VideoDiT(cfg).apply(variables, latents, sigma, text,
                                   condition_mask=None, padding_mask=None, taps=())
    velocity, hidden = ...(..., taps=(0, 8, 27))

* ``latents``: ``[B, T, H, W, C]`` normalised VAE latents (C = ``cfg.latent_channels``).
* ``sigma``: ``[B]`` or ``[B, T]`` flow time in [0, 1] (diffusers convention, never x1000).
* ``text``: ``[B, L, cfg.text_in_dim]`` (projected by Linear+GELU to ``cfg.text_dim``) or
  ``[B, L, cfg.text_dim]`` when ``use_crossattn_projection`` is off.
* ``condition_mask``: ``[B, T]`` 1 on clean conditioning frames (zeros when None).
* ``padding_mask``: ``[B, Hpx, Wpx]`` pixel padding mask, nearest-resized to (H, W) (zeros when None).
* ``taps``: layer indices whose block outputs are returned as ``{layer: [B, T, H/2, W/2, D]}``;
  they are collected inside the ``nn.scan`` over layers, not by a Python loop.

Returns the velocity ``[B, T, H, W, out_channels]`` (fp32) predicting ``noise - x0``.

Diagnostics: applied with ``mutable=["intermediates"]``, every block's text cross-attention probabilities
averaged over heads come back as ``intermediates["blocks"]["block"]["attn2"]["text_attention"] =
([num_layers, B, T/pt H/ph W/pw, L],)`` (video tokens in row-major ``(t, i, j)`` order; each row sums to 1 over
the ``L`` text tokens); without it nothing extra is computed.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.config.errors import ConfigError
from agra_jax.models.layers import (
    RMSNorm,
    apply_rope,
    attention,
    dense,
    gelu_exact,
    layer_norm,
    nearest_resize_indices,
    remat_policy,
    rope_3d_angles,
    timestep_sinusoid,
)
from agra_jax.models.video_dit_config import VideoDiTConfig

F32 = jnp.float32


class AdaLNModulation(nn.Module):
    """``Linear(D->r) . SiLU`` then ``Linear(r->n*D)`` plus the shared adaLN-LoRA vector, in fp32."""

    cfg: VideoDiTConfig
    chunks: int

    @nn.compact
    def __call__(self, t_emb: jax.Array, adaln_lora: jax.Array) -> list[jax.Array]:
        d = self.cfg.hidden_size
        h = dense(self.cfg.adaln_lora_dim, "linear_1", ("embed", "adaln"))(nn.silu(t_emb.astype(F32)))
        h = dense(self.chunks * d, "linear_2", ("adaln_in", "modulation"))(h)
        h = h + adaln_lora[..., : self.chunks * d].astype(F32)
        return jnp.split(h, self.chunks, axis=-1)


class Attention(nn.Module):
    """Multi-head attention with per-head q/k RMSNorm and optional RoPE (self) or context (cross)."""

    cfg: VideoDiTConfig
    kv_axis: str = "embed"

    @nn.compact
    def __call__(self, x: jax.Array, context: jax.Array | None = None, rope: tuple | None = None) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        kv_in = x if context is None else context
        b = x.shape[0]
        heads = (cfg.num_heads, cfg.head_dim)
        q = dense(cfg.hidden_size, "to_q", ("embed", "heads"), dtype=dtype)(x).reshape(b, -1, *heads)
        k = dense(cfg.hidden_size, "to_k", (self.kv_axis, "heads"), dtype=dtype)(kv_in).reshape(b, -1, *heads)
        v = dense(cfg.hidden_size, "to_v", (self.kv_axis, "heads"), dtype=dtype)(kv_in).reshape(b, -1, *heads)
        q = RMSNorm(cfg.qk_norm_eps, "head_dim", dtype=F32, name="norm_q")(q)
        k = RMSNorm(cfg.qk_norm_eps, "head_dim", dtype=F32, name="norm_k")(k)
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        if context is not None and self.is_mutable_collection("intermediates"):  # diagnostics: text attention
            logits = jnp.einsum("bqhd,bkhd->bhqk", q.astype(F32), k.astype(F32)) / np.sqrt(cfg.head_dim)
            self.sow("intermediates", "text_attention", jax.nn.softmax(logits, axis=-1).mean(axis=1))
        out = attention(q.astype(dtype), k.astype(dtype), v.astype(dtype), implementation=cfg.attention_impl)
        out = out.reshape(b, -1, cfg.hidden_size)
        return dense(cfg.hidden_size, "to_out", ("heads", "embed"), dtype=dtype)(out)


class FeedForward(nn.Module):
    cfg: VideoDiTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.cfg.dtype)
        inner = int(self.cfg.hidden_size * self.cfg.mlp_ratio)
        h = gelu_exact(dense(inner, "proj_in", ("embed", "mlp"), dtype=dtype)(x))
        return dense(self.cfg.hidden_size, "proj_out", ("mlp", "embed"), dtype=dtype)(h)


def _modulate(x: jax.Array, shift: jax.Array, scale: jax.Array, frames: int, eps: float) -> jax.Array:
    """``LN(x) * (1 + scale) + shift`` with per-frame ``shift/scale [B, T, D]`` over ``x [B, T*HW, D]``."""
    b, n, d = x.shape
    y = layer_norm(x, eps).reshape(b, frames, n // frames, d)
    y = y * (1.0 + scale[:, :, None, :]) + shift[:, :, None, :]
    return y.reshape(b, n, d)


def _gated(x: jax.Array, gate: jax.Array, frames: int) -> jax.Array:
    b, n, d = x.shape
    return (x.reshape(b, frames, n // frames, d) * gate[:, :, None, :].astype(x.dtype)).reshape(b, n, d)


class CosmosBlock(nn.Module):
    """One DiT block: adaLN-modulated self-attention (RoPE), cross-attention to text, GELU MLP."""

    cfg: VideoDiTConfig

    @nn.compact
    def __call__(self, x, t_emb, adaln_lora, context, rope_cos, rope_sin):
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        frames = t_emb.shape[1]
        shift, scale, gate = AdaLNModulation(cfg, 3, name="norm1")(t_emb, adaln_lora)
        h = _modulate(x, shift, scale, frames, cfg.norm_eps).astype(dtype)
        x = x + _gated(Attention(cfg, name="attn1")(h, rope=(rope_cos, rope_sin)), gate, frames)
        shift, scale, gate = AdaLNModulation(cfg, 3, name="norm2")(t_emb, adaln_lora)
        h = _modulate(x, shift, scale, frames, cfg.norm_eps).astype(dtype)
        x = x + _gated(Attention(cfg, kv_axis="text_kv", name="attn2")(h, context=context), gate, frames)
        shift, scale, gate = AdaLNModulation(cfg, 3, name="norm3")(t_emb, adaln_lora)
        h = _modulate(x, shift, scale, frames, cfg.norm_eps).astype(dtype)
        x = x + _gated(FeedForward(cfg, name="ff")(h), gate, frames)
        return nn.with_logical_constraint(x, ("activation_batch", "activation_length", "activation_embed"))


class _ScannedBlock(nn.Module):
    """Scan body: applies block ``layer`` and writes its output into tap slot ``slots[layer]``."""

    cfg: VideoDiTConfig

    @nn.compact
    def __call__(self, carry, layer, t_emb, adaln_lora, context, rope_cos, rope_sin, slots):
        x, taps = carry
        block = CosmosBlock
        policy = remat_policy(self.cfg.remat)
        if self.cfg.remat != "none":
            block = nn.remat(CosmosBlock, policy=policy, prevent_cse=False)
        x = block(self.cfg, name="block")(x, t_emb, adaln_lora, context, rope_cos, rope_sin)
        taps = jax.lax.dynamic_update_index_in_dim(taps, x.astype(taps.dtype), slots[layer], axis=0)
        return (x, taps), None


class VideoDiT(nn.Module):
    """The Cosmos-Predict2.5 DiT; see the module docstring for the call signature."""

    cfg: VideoDiTConfig

    @nn.compact
    def __call__(
        self,
        latents: jax.Array,
        sigma: jax.Array,
        text: jax.Array,
        condition_mask: jax.Array | None = None,
        padding_mask: jax.Array | None = None,
        taps: Sequence[int] = (),
    ):
        cfg = self.cfg.validate()
        dtype = jnp.dtype(cfg.dtype)
        b, t, h, w, _ = latents.shape
        grid = cfg.validate_input(latents.shape)
        taps = tuple(sorted(set(int(i) for i in taps)))
        bad = [i for i in taps if not 0 <= i < cfg.num_layers]
        if bad:
            raise ConfigError(f"taps {bad} out of range for VideoDiTConfig.num_layers={cfg.num_layers}")

        # 1. input channels: [latents | condition mask | padding mask]
        channels = [latents.astype(F32)]
        if cfg.condition_mask_channel:
            cond = jnp.zeros((b, t), F32) if condition_mask is None else condition_mask.astype(F32)
            if cond.shape != (b, t):
                raise ConfigError(f"condition_mask must be [B, T] = {(b, t)}, got {cond.shape}")
            channels.append(jnp.broadcast_to(cond[:, :, None, None, None], (b, t, h, w, 1)))
        if cfg.padding_mask_channel:
            if padding_mask is None:
                pad = jnp.zeros((b, h, w), F32)
            else:
                if padding_mask.ndim != 3 or padding_mask.shape[0] not in (1, b):
                    raise ConfigError(f"padding_mask must be [B, Hpx, Wpx], got {padding_mask.shape}")
                rows = nearest_resize_indices(padding_mask.shape[1], h)
                cols = nearest_resize_indices(padding_mask.shape[2], w)
                pad = jnp.broadcast_to(padding_mask.astype(F32)[:, rows][:, :, cols], (b, h, w))
            channels.append(jnp.broadcast_to(pad[:, None, :, :, None], (b, t, h, w, 1)))
        x = jnp.concatenate(channels, axis=-1)

        # 2. patchify: feature order (c, pt, ph, pw) as in diffusers/NVIDIA
        pt, ph, pw = cfg.patch_size
        gt, gh, gw = grid
        c_in = x.shape[-1]
        x = x.reshape(b, gt, pt, gh, ph, gw, pw, c_in).transpose(0, 1, 3, 5, 7, 2, 4, 6)
        x = x.reshape(b, gt * gh * gw, c_in * pt * ph * pw)
        x = dense(cfg.hidden_size, "patch_embed", ("patch_in", "embed"), dtype=dtype)(x.astype(dtype))

        # 3. time embedding per latent frame (fp32 island)
        sigma = jnp.asarray(sigma, F32)
        if sigma.ndim == 1:
            sigma = jnp.broadcast_to(sigma[:, None], (b, gt))
        elif sigma.shape != (b, gt):
            raise ConfigError(f"sigma must be [B] or [B, T] = {(b, gt)}, got {sigma.shape}")
        emb = timestep_sinusoid(sigma, cfg.hidden_size)
        with_lora = dense(cfg.hidden_size, "time_embed_linear_1", ("embed", "embed_out"))(emb)
        adaln_lora = dense(3 * cfg.hidden_size, "time_embed_linear_2", ("embed_out", "modulation"))(nn.silu(with_lora))
        t_emb = RMSNorm(1e-6, "embed", dtype=F32, name="time_embed_norm")(emb)

        # 4. text context
        if cfg.use_crossattn_projection:
            if text.shape[-1] != cfg.text_in_dim:
                raise ConfigError(f"text width {text.shape[-1]} != VideoDiTConfig.text_in_dim={cfg.text_in_dim}")
            context = gelu_exact(
                dense(cfg.text_dim, "crossattn_proj", ("text_in", "text_embed"), dtype=dtype, use_bias=True)(
                    text.astype(dtype)
                )
            )
        else:
            if text.shape[-1] != cfg.text_dim:
                raise ConfigError(f"text width {text.shape[-1]} != VideoDiTConfig.text_dim={cfg.text_dim}")
            context = text.astype(dtype)

        # 5. blocks under nn.scan; taps are written into slots of a carried buffer
        cos_sin = rope_3d_angles(grid, cfg.head_dim, cfg.rope_scale)
        rope_cos, rope_sin = jnp.asarray(np.cos(cos_sin)), jnp.asarray(np.sin(cos_sin))
        slot_table = np.full((cfg.num_layers,), len(taps), np.int32)
        for slot, layer in enumerate(taps):
            slot_table[layer] = slot
        tap_buffer = jnp.zeros((len(taps) + 1, *x.shape), dtype)
        x = nn.with_logical_constraint(x.astype(dtype), ("activation_batch", "activation_length", "activation_embed"))
        scan = nn.scan(
            _ScannedBlock,
            variable_axes={"params": 0, "intermediates": 0},
            split_rngs={"params": True},
            in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast),
            length=cfg.num_layers,
            unroll=cfg.scan_unroll,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )
        (x, tap_buffer), _ = scan(cfg, name="blocks")(
            (x, tap_buffer),
            jnp.arange(cfg.num_layers),
            t_emb,
            adaln_lora,
            context,
            rope_cos,
            rope_sin,
            jnp.asarray(slot_table),
        )

        # 6. final adaLN layer (fp32 island) and unpatchify in (ph, pw, pt, C) order
        shift, scale = AdaLNModulation(cfg, 2, name="norm_out")(t_emb, adaln_lora)
        y = _modulate(x, shift, scale, gt, cfg.norm_eps)
        y = dense(pt * ph * pw * cfg.out_channels, "proj_out", ("embed", "patch_out"))(y)
        y = y.reshape(b, gt, gh, gw, ph, pw, pt, cfg.out_channels).transpose(0, 1, 6, 2, 4, 3, 5, 7)
        velocity = y.reshape(b, gt * pt, gh * ph, gw * pw, cfg.out_channels)
        if not taps:
            return velocity
        hidden = {layer: tap_buffer[slot].reshape(b, gt, gh, gw, cfg.hidden_size) for slot, layer in enumerate(taps)}
        return velocity, hidden


def init_video_dit(
    cfg: VideoDiTConfig, rng: jax.Array, batch: int = 1, grid: tuple[int, int, int] = (2, 4, 4), text_len: int = 8
):
    """Initialise parameters from dummy inputs of a small latent grid (params don't depend on it)."""
    model = VideoDiT(cfg)
    t, h, w = (g * p for g, p in zip(grid, cfg.patch_size, strict=True))
    latents = jnp.zeros((batch, t, h, w, cfg.latent_channels))
    text_w = cfg.text_in_dim if cfg.use_crossattn_projection else cfg.text_dim
    return model, model.init(rng, latents, jnp.zeros((batch,)), jnp.zeros((batch, text_len, text_w)))
