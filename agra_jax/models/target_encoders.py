"""Frozen target encoders in Flax Linen: DINOv2 ViT-S/B/L/g (with/without registers) and SigLIP towers.

``VisionTransformer(cfg).apply(variables, pixels)`` takes normalised pixels ``[B, H, W, 3]``
(:func:`preprocess` makes them from uint8 frames) and returns the patch tokens ``[B, H/P, W/P, D]``
after the final norm (DINOv2 ``norm`` / ``layernorm``; SigLIP ``post_layernorm``). With
``return_all=True`` it returns a dict with ``patch_tokens``, ``cls_token`` ``[B, D]`` (DINOv2),
``register_tokens`` ``[B, R, D]`` (register models) and ``pooled`` ``[B, D]`` (the CLS token, or the
SigLIP MAP head's ``pooler_output`` when ``use_head``). Token order inside the network is
``[CLS, registers, patches]`` (registers get no position embedding), as in DINOv2.

Numerics follow the PyTorch models: two-pass LayerNorm (eps 1e-6), exact erf GELU (DINOv2) or tanh
GELU (SigLIP ``gelu_pytorch_tanh``), LayerScale, SwiGLU ``w3(silu(x1) * x2)`` with ``x1, x2 = w12(x)``,
and the position-embedding resize rule of the weights' source, computed in float32.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from agra_jax.models.layers import TokenDense, attention, dense
from agra_jax.models.target_encoder_config import TargetEncoderConfig
from agra_jax.models.vit_resize import resize_2d, resize_pos_grid

ACT_AXES = ("activation_batch", "activation_length", "activation_embed")


def _layer_norm(cfg: TargetEncoderConfig, name: str) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=cfg.layer_norm_eps,
        use_fast_variance=False,
        dtype=cfg.compute_dtype,
        param_dtype=cfg.weight_dtype,
        scale_init=nn.with_logical_partitioning(nn.initializers.ones, ("norm",)),
        bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("norm",)),
        name=name,
    )


def _linear(cfg: TargetEncoderConfig, features: int, name: str, axes: tuple[str, str]) -> TokenDense:
    return dense(features, name, axes, dtype=cfg.compute_dtype, use_bias=True, param_dtype=cfg.weight_dtype)


def _activation(cfg: TargetEncoderConfig, x: jax.Array) -> jax.Array:
    return jax.nn.gelu(x, approximate=cfg.family == "siglip")


class SelfAttention(nn.Module):
    cfg: TargetEncoderConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        b, n, d = x.shape
        heads = [
            _linear(cfg, d, name, ("embed", "heads"))(x).reshape(b, n, cfg.num_heads, cfg.head_dim)
            for name in ("query", "key", "value")
        ]
        out = attention(*heads, implementation=cfg.attention_impl).reshape(b, n, d)
        return _linear(cfg, d, "out", ("heads", "embed"))(out)


class FeedForward(nn.Module):
    cfg: TargetEncoderConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        d = x.shape[-1]
        if cfg.ffn == "swiglu":
            x1, x2 = jnp.split(_linear(cfg, 2 * cfg.mlp_dim, "w12", ("embed", "mlp"))(x), 2, axis=-1)
            return _linear(cfg, d, "w3", ("mlp", "embed"))(jax.nn.silu(x1) * x2)
        h = _activation(cfg, _linear(cfg, cfg.mlp_dim, "fc1", ("embed", "mlp"))(x))
        return _linear(cfg, d, "fc2", ("mlp", "embed"))(h)


class Block(nn.Module):
    """Pre-norm block: ``x + ls1 * attn(norm1(x))``, then ``x + ls2 * ffn(norm2(x))`` (LayerScale: DINOv2)."""

    cfg: TargetEncoderConfig

    @nn.compact
    def __call__(self, x: jax.Array, _=None):
        cfg = self.cfg
        d = cfg.hidden_size

        def scale(name: str, y: jax.Array) -> jax.Array:
            if cfg.family != "dinov2":
                return y
            init = nn.with_logical_partitioning(nn.initializers.ones, ("norm",))
            return y * self.param(name, init, (d,), cfg.weight_dtype).astype(y.dtype)

        x = x + scale("ls1", SelfAttention(cfg, name="attn")(_layer_norm(cfg, "norm1")(x)))
        x = x + scale("ls2", FeedForward(cfg, name="mlp")(_layer_norm(cfg, "norm2")(x)))
        return nn.with_logical_constraint(x, ACT_AXES), None


class MAPHead(nn.Module):
    """SigLIP multi-head attention pooling: a learned probe attends to the tokens (``torch.nn.MultiheadAttention``
    with fused ``in_proj``), then ``h + mlp(layernorm(h))``; returns ``[B, D]``."""

    cfg: TargetEncoderConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.cfg
        b, n, d = x.shape
        init = nn.with_logical_partitioning(nn.initializers.normal(1.0), ("embed",))
        probe = jnp.broadcast_to(self.param("probe", init, (d,), cfg.weight_dtype).astype(x.dtype), (b, 1, d))
        in_proj = _linear(cfg, 3 * d, "in_proj", ("embed", "heads"))  # one module: rows [q | k | v]
        q = in_proj(probe)[..., :d].reshape(b, 1, cfg.num_heads, cfg.head_dim)
        k, v = jnp.split(in_proj(x)[..., d:], 2, axis=-1)
        k, v = (t.reshape(b, n, cfg.num_heads, cfg.head_dim) for t in (k, v))
        h = attention(q, k, v, implementation=cfg.attention_impl).reshape(b, 1, d)
        h = _linear(cfg, d, "out_proj", ("heads", "embed"))(h)
        h = h + FeedForward(cfg, name="mlp")(_layer_norm(cfg, "layernorm")(h))
        return h[:, 0]


class VisionTransformer(nn.Module):
    """DINOv2 / SigLIP vision tower; see the module docstring for inputs and outputs."""

    cfg: TargetEncoderConfig

    @nn.compact
    def __call__(self, pixels: jax.Array, mask: jax.Array | None = None, *, return_all: bool = False):
        """``pixels``: ``[B, H, W, 3]`` normalised. ``mask``: optional ``[B, H/P, W/P]`` bool, True
        replaces that patch embedding by ``mask_token`` (DINOv2 ``bool_masked_pos`` / iBOT masking)."""
        cfg = self.cfg
        if pixels.ndim != 4 or pixels.shape[-1] != 3:
            raise ValueError(f"{cfg.family} expects pixels [B, H, W, 3], got shape {pixels.shape}")
        gh, gw = cfg.patch_grid(pixels.shape[1], pixels.shape[2])
        dt, wdt, d, m = cfg.compute_dtype, cfg.weight_dtype, cfg.hidden_size, cfg.pos_grid
        kernel_init = nn.with_logical_partitioning(nn.initializers.lecun_normal(), (None, None, "patch_in", "embed"))
        x = nn.Conv(
            d,
            (cfg.patch_size, cfg.patch_size),
            strides=(cfg.patch_size, cfg.patch_size),
            padding="VALID",
            dtype=dt,
            param_dtype=wdt,
            kernel_init=kernel_init,
            bias_init=nn.with_logical_partitioning(nn.initializers.zeros, ("embed",)),
            name="patch_embed",
        )(pixels.astype(dt))
        b = x.shape[0]

        def param(name: str, shape: tuple[int, ...], axes: tuple[str | None, ...]) -> jax.Array:
            init = nn.with_logical_partitioning(nn.initializers.normal(0.02), axes)
            return self.param(name, init, shape, wdt)

        if cfg.has_cls:
            mask_token = param("mask_token", (d,), ("embed",))
            if mask is not None:
                if mask.shape != (b, gh, gw):
                    raise ValueError(f"mask shape {mask.shape} must be the patch grid {(b, gh, gw)}")
                x = jnp.where(mask[..., None], mask_token.astype(dt), x)
        elif mask is not None:
            raise ValueError("SigLIP towers have no mask token; pass mask=None")

        n_pos = m * m + int(cfg.has_cls)
        pos = param("pos_embed", (n_pos, d), (None, "embed"))
        pos_grid = resize_pos_grid(pos[int(cfg.has_cls) :].reshape(m, m, d), (gh, gw), cfg.pos_resize)
        x = (x + pos_grid.astype(dt)).reshape(b, gh * gw, d)
        prefix = []
        if cfg.has_cls:
            cls = param("cls_token", (d,), ("embed",)).astype(jnp.float32) + pos[0].astype(jnp.float32)
            prefix.append(jnp.broadcast_to(cls.astype(dt), (b, 1, d)))
        if cfg.num_registers:
            reg = param("register_tokens", (cfg.num_registers, d), (None, "embed"))
            prefix.append(jnp.broadcast_to(reg.astype(dt), (b, cfg.num_registers, d)))
        x = nn.with_logical_constraint(jnp.concatenate([*prefix, x], axis=1), ACT_AXES)

        scan = nn.scan(
            Block,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            length=cfg.num_layers,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )
        x, _ = scan(cfg, name="blocks")(x, None)
        x = _layer_norm(cfg, "norm")(x)

        patches = x[:, cfg.num_prefix_tokens :].reshape(b, gh, gw, d)
        if not return_all:
            if cfg.use_head and self.is_initializing():  # create the head's parameters; unused here
                MAPHead(cfg, name="head")(x)
            return patches
        out = {"patch_tokens": patches}
        if cfg.has_cls:
            out["cls_token"] = out["pooled"] = x[:, 0]
        if cfg.num_registers:
            out["register_tokens"] = x[:, 1 : 1 + cfg.num_registers]
        if cfg.use_head:
            out["pooled"] = MAPHead(cfg, name="head")(x)
        return out


def init_target_encoder(cfg: TargetEncoderConfig, rng: jax.Array, batch: int = 1):
    """``(module, variables)`` initialised on a dummy input at the native position grid."""
    model = VisionTransformer(cfg.validate())
    side = cfg.pos_grid * cfg.patch_size
    return model, model.init(rng, jnp.zeros((batch, side, side, 3), jnp.float32))


def abstract_params(cfg: TargetEncoderConfig) -> dict:
    """Unboxed parameter ``ShapeDtypeStruct`` tree via ``jax.eval_shape`` (allocates nothing)."""
    shapes = jax.eval_shape(lambda: init_target_encoder(cfg, jax.random.PRNGKey(0))[1])
    unbox = lambda x: getattr(x, "value", x)
    return jax.tree_util.tree_map(unbox, shapes, is_leaf=lambda x: hasattr(x, "value"))["params"]


def param_count(cfg: TargetEncoderConfig) -> int:
    return sum(int(x.size) for x in jax.tree_util.tree_leaves(abstract_params(cfg)))


def preprocess(frames: jax.Array, cfg: TargetEncoderConfig) -> jax.Array:
    """uint8 (or 0..255 float) frames ``[..., H, W, 3]`` -> normalised encoder input ``[..., h, w, 3]`` fp32.

    Resize to ``cfg.image_size`` with torch's antialiased bicubic (``F.interpolate(bicubic,
    antialias=True)`` = torchvision ``Resize(BICUBIC, antialias=True)`` on tensors, PIL-like), clamp to
    [0, 255], scale by 1/255, then ``(x - mean) / std`` (ImageNet for DINOv2, 0.5/0.5 for SigLIP).
    """
    if frames.ndim < 3 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [..., H, W, 3] RGB, got shape {frames.shape}")
    x = frames.astype(jnp.float32)
    if tuple(frames.shape[-3:-1]) != tuple(cfg.image_size):
        x = resize_2d(x, cfg.image_size, method="cubic", antialias=True)
    x = jnp.clip(x, 0.0, 255.0) / 255.0
    return (x - jnp.asarray(cfg.mean, jnp.float32)) / jnp.asarray(cfg.std, jnp.float32)
