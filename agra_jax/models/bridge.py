"""Multi-layer bridge from video-DiT hidden states to the action DiT's guidance ``G_j`` (Flax Linen),
twin of ``agra_jax.torch_ref.bridge.Bridge``.

``Proj`` = affine LayerNorm + ``num_layers`` pre-norm self-attention blocks at the cross-attention
width (GR00T's ``vlln`` + ``vl_self_attention``: ``x += Attn(LN_1(x))``, ``x += FF(LN_3(x))``,
GELU(tanh), affine LayerNorms, biases everywhere; layers under ``nn.scan``).

``Bridge(cfg, num_blocks).apply(v, hidden)`` with ``hidden [S, B, Nv, D]``: the ``S`` tapped layers
(``BridgeConfig.sources``; ``S`` divides ``num_blocks``). One shared ``Proj`` folds ``S`` into the batch;
``shared=False`` applies one ``Proj_j`` per tap (``nn.vmap``, params stacked on a leading ``taps`` axis).
Returns ``G [num_blocks, B, Nv, D]``: block ``j`` gets tap ``j S // num_blocks`` (each tap repeated over
``num_blocks / S`` consecutive blocks; ``S = 1`` is BridgeL8).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from agra_jax.models.layers import attention, dense, remat_policy
from agra_jax.models.wam_config import BridgeConfig

F32 = jnp.float32


class AffineLayerNorm(nn.Module):
    """``torch.nn.LayerNorm`` with weight/bias (statistics in fp32); params ``scale``/``bias``."""

    eps: float = 1e-5
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        d = x.shape[-1]
        scale = self.param("scale", nn.with_logical_partitioning(nn.initializers.ones, ("norm",)), (d,))
        bias = self.param("bias", nn.with_logical_partitioning(nn.initializers.zeros, ("norm",)), (d,))
        x32 = x.astype(F32)
        mean = jnp.mean(x32, axis=-1, keepdims=True)
        var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
        y = (x32 - mean) * jax.lax.rsqrt(var + self.eps) * scale + bias
        return y.astype(jnp.dtype(self.dtype))


class BridgeBlock(nn.Module):
    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg, dtype = self.cfg, jnp.dtype(self.cfg.dtype)
        b, n, d = x.shape
        h = AffineLayerNorm(cfg.norm_eps, cfg.dtype, name="norm1")(x)
        q, k, v = (
            dense(d, f"to_{p}", ("embed", "heads"), dtype=dtype, use_bias=True)(h).reshape(
                b, n, cfg.num_heads, cfg.head_dim
            )
            for p in "qkv"
        )
        a = attention(q, k, v, implementation=cfg.attention_impl).reshape(b, n, d)
        x = x + dense(d, "to_out", ("heads", "embed"), dtype=dtype, use_bias=True)(a)
        h = AffineLayerNorm(cfg.norm_eps, cfg.dtype, name="norm3")(x)
        h = dense(cfg.ff_mult * d, "proj_in", ("embed", "mlp"), dtype=dtype, use_bias=True)(h)
        return x + dense(d, "proj_out", ("mlp", "embed"), dtype=dtype, use_bias=True)(jax.nn.gelu(h, approximate=True))


class _ScannedBridgeBlock(nn.Module):
    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x, _):
        block = BridgeBlock
        if self.cfg.remat != "none":
            block = nn.remat(BridgeBlock, policy=remat_policy(self.cfg.remat), prevent_cse=False)
        return block(self.cfg, name="block")(x), None


class Proj(nn.Module):
    """``LayerNorm`` + ``num_layers`` self-attention blocks; ``[B, Nv, D] -> [B, Nv, D]``."""

    cfg: BridgeConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        x = AffineLayerNorm(cfg.norm_eps, cfg.dtype, name="norm")(x)
        scan = nn.scan(
            _ScannedBridgeBlock,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            length=cfg.num_layers,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )
        x, _ = scan(cfg, name="blocks")(x, None)
        return x


def num_taps(cfg: BridgeConfig, num_blocks: int) -> int:
    """``S``: ``len(cfg.taps)``, or one per action block (Eq. l_j) when ``taps`` is None."""
    return num_blocks if cfg.taps is None else len(cfg.taps)


def _batch_sharded(x: jax.Array) -> jax.Array:
    return nn.with_logical_constraint(x, ("activation_batch", "activation_length", "activation_embed"))


class Bridge(nn.Module):
    """See the module docstring. ``num_blocks``: action-DiT blocks (length of the output)."""

    cfg: BridgeConfig
    num_blocks: int

    @nn.compact
    def __call__(self, hidden: jax.Array) -> jax.Array:
        cfg = self.cfg.validate()
        s, b, n, d = hidden.shape
        want = num_taps(cfg, self.num_blocks)
        if s != want or d != cfg.width or self.num_blocks % s:
            raise ValueError(
                f"bridge input must be [{want} taps, B, Nv, width={cfg.width}] (taps={cfg.taps}, dividing"
                f" num_blocks={self.num_blocks}), got {hidden.shape}"
            )
        if cfg.shared or s == 1:
            # Fold the sources into the batch sample-major ([B, S] -> B*S): with the batch axis sharded, each
            # device's rows stay one contiguous block, so the fold keeps the sharding. Source-major ([S, B] ->
            # S*B) interleaves the shards and XLA replicated the bridge on every device: the real config's step
            # (fsdp 8, CPU AOT) ran the global batch's bridge per device, temporary memory 1,850 -> 280 GB.
            x = _batch_sharded(jnp.swapaxes(hidden, 0, 1).reshape(b * s, n, d))
            g = jnp.swapaxes(Proj(cfg, name="proj")(x).reshape(b, s, n, d), 0, 1)
        else:
            per_tap = nn.vmap(
                Proj,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=0,
                metadata_params={nn.PARTITION_NAME: "taps"},
            )
            g = per_tap(cfg, name="proj")(hidden)
        return g if s == self.num_blocks else jnp.repeat(g, self.num_blocks // s, axis=0)
