"""GR00T-style flow-matching action DiT in Flax Linen (paper appendix C), twin of
``agra_jax.torch_ref.action_dit.ActionDiT``.

Token sequence ``[state (1), future tokens (F), noisy actions (K)]`` of width ``D = heads * head_dim``:

* state token: per-embodiment MLP ``max_state_dim -> state_hidden -> D`` (ReLU);
* action tokens: per-embodiment encoder ``W3(swish(W2([W1 a, sin_cos(bucket)])))`` + learned positions;
* future tokens: learned, shared by every sample (none when ``num_future_tokens = 0``).

Each of the ``num_blocks`` blocks (under ``nn.scan``): ``x += SelfAttn(AdaLN_1(x, temb))``,
``x += CrossAttn(AdaLN_2(x, temb), G_j)``, ``x += FF(LN(x))``; ``AdaLN(x) = LN(x)(1 + scale) + shift``
with ``[scale, shift] = Linear(SiLU(temb))``. Output: ``LN(x)(1 + scale) + shift`` with
``[shift, scale] = proj_out_1(SiLU(temb))``, ``proj_out_2``, then the per-embodiment decoder on the
last K tokens. ``temb`` is the diffusers ``Timesteps(flip_sin_to_cos, shift 1)`` + MLP of the bucket.

Public methods (``apply(..., method=...)``)::

    kv = ActionDiT(cfg).apply(v, guidance, method="guidance_kv")    # guidance [N, B, Nv, Dc]
    vel = ActionDiT(cfg).apply(v, kv, state, noisy_actions, tau, embodiment_id, method="velocity")
    vel = ActionDiT(cfg).apply(v, guidance, state, noisy_actions, tau, embodiment_id)  # both

``state [B, max_state_dim]``, ``noisy_actions [B, K, max_action_dim]``, ``tau [B]`` (1 = noise),
``embodiment_id int [B]``; returns the velocity ``[B, K, max_action_dim]`` (fp32). The cross-attention
K/V of every block depend only on the guidance, so the sampler computes them once.

Diagnostics: applied with ``mutable=["intermediates"]``, ``velocity`` also returns each block's
cross-attention probabilities ``intermediates["blocks"]["block"]["attn2"]["attention"] = ([N, B, H, Nq, Nv],)``
(``Nq = 1 + F + K`` queries in the token order above); without it nothing extra is computed.
"""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from agra_jax.models.flow import tau_bucket
from agra_jax.models.layers import attention, dense, layer_norm, remat_policy, timestep_sinusoid
from agra_jax.models.wam_config import ActionDiTConfig

F32 = jnp.float32


def diffusers_timesteps(t: jax.Array, dim: int, shift: float = 1.0, max_period: float = 10000.0) -> jax.Array:
    """diffusers ``Timesteps(dim, flip_sin_to_cos=True, downscale_freq_shift=shift)``: ``[cos, sin]``
    of ``t * exp(-ln(P) i / (dim/2 - shift))``; ``t [B]`` -> ``[B, dim]`` fp32."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=F32) / (half - shift))
    angles = jnp.asarray(t, F32)[:, None] * freqs
    return jnp.concatenate([jnp.cos(angles), jnp.sin(angles)], axis=-1)


# Logical axes of the head's activations: the batch stays split over the mesh's batch axes. Without these the
# partitioner follows the FSDP-sharded per-embodiment kernels (``take`` over ``[E, in, out]``) and runs the whole
# head on the global batch on every chip, reducing partial sums in full (issue 32).
_TOKENS = ("activation_batch", "activation_length", "activation_embed")
_HEADS = ("activation_batch", "activation_length", "activation_heads", None)


def _per_sample(x: jax.Array, axes: tuple) -> jax.Array:
    return nn.with_logical_constraint(x, axes[: x.ndim])


class EmbodimentLinear(nn.Module):
    """GR00T ``CategorySpecificLinear``: ``x @ kernel[id] + bias[id]``, ``kernel [E, in, out]``.

    Init ``N(0, 1/in)``. GR00T draws ``0.02 N(0, 1)``, which at its widths (1024-1536) is about
    ``0.6-0.8 / sqrt(in)``; at small widths the fixed 0.02 shrinks the signal by ~10x per layer and the
    head barely trains (measured on the toy world: action loss 1.55 -> 1.38 in 400 head-only steps).
    """

    features: int
    num_embodiments: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, embodiment_id: jax.Array) -> jax.Array:
        init = nn.initializers.variance_scaling(1.0, "fan_in", "normal", in_axis=-2, out_axis=-1, batch_axis=(0,))
        kernel = self.param(
            "kernel",
            nn.with_logical_partitioning(init, ("embodiment", "embed", "mlp")),
            (self.num_embodiments, x.shape[-1], self.features),
        )
        bias = self.param(
            "bias",
            nn.with_logical_partitioning(nn.initializers.zeros, ("embodiment", "mlp")),
            (self.num_embodiments, self.features),
        )
        dtype = jnp.dtype(self.dtype)
        # each sample's kernel, gathered where the sample is (an FSDP all-gather of the rows its samples use)
        w = _per_sample(jnp.take(kernel, embodiment_id, axis=0).astype(dtype), ("activation_batch", None, None))
        b = _per_sample(jnp.take(bias, embodiment_id, axis=0).astype(dtype), ("activation_batch", None))
        return _per_sample(jnp.einsum("bni,bio->bno", x.astype(dtype), w) + b[:, None, :], _TOKENS)


class EmbodimentMLP(nn.Module):
    """GR00T ``CategorySpecificMLP``: ``layer2(relu(layer1(x)))``, per embodiment."""

    hidden: int
    features: int
    num_embodiments: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, embodiment_id: jax.Array) -> jax.Array:
        h = nn.relu(EmbodimentLinear(self.hidden, self.num_embodiments, self.dtype, name="layer1")(x, embodiment_id))
        return EmbodimentLinear(self.features, self.num_embodiments, self.dtype, name="layer2")(h, embodiment_id)


class ActionEncoder(nn.Module):
    """GR00T ``MultiEmbodimentActionEncoder``: ``W3(swish(W2([W1 a, [sin, cos](bucket)])))``."""

    width: int
    num_embodiments: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, actions: jax.Array, bucket: jax.Array, embodiment_id: jax.Array) -> jax.Array:
        e, dt = self.num_embodiments, self.dtype
        a = EmbodimentLinear(self.width, e, dt, name="W1")(actions, embodiment_id)
        tau_emb = timestep_sinusoid(bucket.astype(F32), self.width, flip_sin_to_cos=False)
        tau_emb = jnp.broadcast_to(tau_emb[:, None, :], a.shape).astype(a.dtype)
        x = nn.swish(EmbodimentLinear(self.width, e, dt, name="W2")(jnp.concatenate([a, tau_emb], -1), embodiment_id))
        return EmbodimentLinear(self.width, e, dt, name="W3")(x, embodiment_id)


def _heads(x: jax.Array, heads: int, head_dim: int) -> jax.Array:
    return x.reshape(x.shape[0], x.shape[1], heads, head_dim)


class _AdaLN(nn.Module):
    """``LN(x)(1 + scale) + shift``, ``[scale, shift] = linear(SiLU(temb))`` (fp32 island)."""

    eps: float

    @nn.compact
    def __call__(self, x: jax.Array, temb: jax.Array) -> jax.Array:
        d = x.shape[-1]
        mod = dense(2 * d, "linear", ("embed", "modulation"), use_bias=True)(nn.silu(temb.astype(F32)))
        scale, shift = jnp.split(mod, 2, axis=-1)
        return layer_norm(x, self.eps) * (1.0 + scale[:, None, :]) + shift[:, None, :]


class _SelfAttention(nn.Module):
    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        d = cfg.hidden_size
        q, k, v = (
            _heads(dense(d, f"to_{p}", ("embed", "heads"), dtype=dtype, use_bias=True)(x), cfg.num_heads, cfg.head_dim)
            for p in "qkv"
        )
        out = attention(q, k, v, implementation=cfg.attention_impl).reshape(x.shape[0], x.shape[1], d)
        return dense(d, "to_out", ("heads", "embed"), dtype=dtype, use_bias=True)(out)


class _CrossAttention(nn.Module):
    """Cross-attention whose K/V (from the guidance) are computed outside, by :class:`_CrossKV`."""

    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, x: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        d = cfg.hidden_size
        q = _heads(dense(d, "to_q", ("embed", "heads"), dtype=dtype, use_bias=True)(x), cfg.num_heads, cfg.head_dim)
        if self.is_mutable_collection("intermediates"):  # diagnostics only: the softmax probabilities
            logits = jnp.einsum("bqhd,bkhd->bhqk", q.astype(F32), k.astype(F32)) / math.sqrt(cfg.head_dim)
            self.sow("intermediates", "attention", jax.nn.softmax(logits, axis=-1))
        out = attention(q, k.astype(dtype), v.astype(dtype), implementation=cfg.attention_impl)
        out = out.reshape(x.shape[0], x.shape[1], d)
        return dense(d, "to_out", ("heads", "embed"), dtype=dtype, use_bias=True)(out)


class _FeedForward(nn.Module):
    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        h = dense(cfg.ff_mult * cfg.hidden_size, "proj_in", ("embed", "mlp"), dtype=dtype, use_bias=True)(x)
        return dense(cfg.hidden_size, "proj_out", ("mlp", "embed"), dtype=dtype, use_bias=True)(
            jax.nn.gelu(h, approximate=True)
        )


class ActionBlock(nn.Module):
    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, x: jax.Array, k: jax.Array, v: jax.Array, temb: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        x = _per_sample(x, _TOKENS)
        h = _AdaLN(cfg.norm_eps, name="norm1")(x, temb).astype(dtype)
        x = x + _SelfAttention(cfg, name="attn1")(h)
        h = _AdaLN(cfg.norm_eps, name="norm2")(x, temb).astype(dtype)
        x = x + _CrossAttention(cfg, name="attn2")(h, k, v)
        h = layer_norm(x, cfg.norm_eps).astype(dtype)
        return x + _FeedForward(cfg, name="ff")(h)


class _ScannedBlock(nn.Module):
    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, x, kv, temb):
        block = ActionBlock
        if self.cfg.remat != "none":
            block = nn.remat(ActionBlock, policy=remat_policy(self.cfg.remat), prevent_cse=False)
        return block(self.cfg, name="block")(x, kv[0], kv[1], temb), None


class _CrossKV(nn.Module):
    """Per-block ``to_k``/``to_v`` of the cross-attention, applied to that block's guidance."""

    cfg: ActionDiTConfig

    @nn.compact
    def __call__(self, carry, guidance):
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        d = cfg.hidden_size
        k = dense(d, "to_k", ("embed", "heads"), dtype=dtype, use_bias=True)(guidance.astype(dtype))
        v = dense(d, "to_v", ("embed", "heads"), dtype=dtype, use_bias=True)(guidance.astype(dtype))
        k, v = (_per_sample(_heads(t, cfg.num_heads, cfg.head_dim), _HEADS) for t in (k, v))
        return carry, (k, v)


def _scan(module, cfg: ActionDiTConfig, in_axes):
    return nn.scan(
        module,
        variable_axes={"params": 0, "intermediates": 0},
        split_rngs={"params": True},
        in_axes=in_axes,
        length=cfg.num_blocks,
        metadata_params={nn.PARTITION_NAME: "layers"},
    )


class ActionDiT(nn.Module):
    """See the module docstring."""

    cfg: ActionDiTConfig

    def setup(self):
        cfg = self.cfg.validate()
        d, e, dt = cfg.hidden_size, cfg.num_embodiments, cfg.dtype
        self.state_encoder = EmbodimentMLP(cfg.state_hidden, d, e, dt)
        self.action_encoder = ActionEncoder(d, e, dt)
        self.action_decoder = EmbodimentMLP(cfg.decoder_hidden, cfg.max_action_dim, e, dt)
        init = nn.initializers.normal(0.02)
        self.position_embedding = self.param(
            "position_embedding", nn.with_logical_partitioning(init, ("positions", "embed")), (cfg.max_seq_len, d)
        )
        if cfg.num_future_tokens:
            self.future_tokens = self.param(
                "future_tokens", nn.with_logical_partitioning(init, ("positions", "embed")), (cfg.num_future_tokens, d)
            )
        self.timestep_linear_1 = dense(d, "timestep_linear_1", ("timestep", "embed"), use_bias=True)
        self.timestep_linear_2 = dense(d, "timestep_linear_2", ("embed", "embed_out"), use_bias=True)
        self.cross_kv = _scan(_CrossKV, cfg, in_axes=0)(cfg)
        self.blocks = _scan(_ScannedBlock, cfg, in_axes=(0, nn.broadcast))(cfg)
        self.proj_out_1 = dense(2 * d, "proj_out_1", ("embed", "modulation"), use_bias=True)
        self.proj_out_2 = dense(cfg.output_dim, "proj_out_2", ("embed", "embed_out"), use_bias=True)

    def guidance_kv(self, guidance: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``guidance [N, B, Nv, Dc]`` (one slice per block) -> K, V ``[N, B, Nv, H, Dh]``."""
        cfg = self.cfg
        if guidance.ndim != 4 or guidance.shape[0] != cfg.num_blocks or guidance.shape[-1] != cfg.cross_attention_dim:
            raise ValueError(
                f"guidance must be [num_blocks={cfg.num_blocks}, B, Nv, cross_attention_dim="
                f"{cfg.cross_attention_dim}], got {guidance.shape}"
            )
        _, kv = self.cross_kv(jnp.zeros((), F32), guidance)
        return kv

    def velocity(self, kv, state, noisy_actions, tau, embodiment_id) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        b, k, da = noisy_actions.shape
        if da != cfg.max_action_dim or state.shape != (b, cfg.max_state_dim):
            raise ValueError(
                f"noisy_actions must be [B, K, max_action_dim={cfg.max_action_dim}] and state [B, max_state_dim="
                f"{cfg.max_state_dim}]; got {noisy_actions.shape} and {state.shape} (pad with wam.pad_to)"
            )
        if k > cfg.max_seq_len:
            raise ValueError(f"action horizon {k} exceeds ActionDiTConfig.max_seq_len={cfg.max_seq_len}")
        state, noisy_actions = _per_sample(state, _TOKENS[::2]), _per_sample(noisy_actions, _TOKENS)
        tau = _per_sample(jnp.broadcast_to(tau, (b,)), _TOKENS)
        bucket = tau_bucket(tau, cfg.num_buckets)
        eid = _per_sample(jnp.broadcast_to(jnp.asarray(embodiment_id, jnp.int32), (b,)), _TOKENS)
        state_tok = self.state_encoder(state[:, None, :].astype(F32), eid)
        action_tok = self.action_encoder(noisy_actions.astype(F32), bucket, eid)
        action_tok = action_tok + self.position_embedding[:k].astype(action_tok.dtype)
        parts = [state_tok]
        if cfg.num_future_tokens:
            parts.append(jnp.broadcast_to(self.future_tokens[None].astype(dtype), (b, *self.future_tokens.shape)))
        x = jnp.concatenate([*(p.astype(dtype) for p in parts), action_tok.astype(dtype)], axis=1)

        temb = diffusers_timesteps(bucket, cfg.timestep_channels)
        temb = _per_sample(self.timestep_linear_2(nn.silu(self.timestep_linear_1(temb))), ("activation_batch", None))
        x, _ = self.blocks(_per_sample(x, _TOKENS), kv, temb)

        shift, scale = jnp.split(self.proj_out_1(nn.silu(temb)), 2, axis=-1)
        y = layer_norm(x, cfg.out_norm_eps) * (1.0 + scale[:, None, :]) + shift[:, None, :]
        y = self.proj_out_2(y)
        return self.action_decoder(y[:, -k:], eid).astype(F32)

    def __call__(self, guidance, state, noisy_actions, tau, embodiment_id) -> jax.Array:
        return self.velocity(self.guidance_kv(guidance), state, noisy_actions, tau, embodiment_id)
