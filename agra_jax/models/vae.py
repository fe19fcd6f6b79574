"""Wan2.1 VAE (the latent space of Cosmos-Predict2.5) in Flax Linen, channels-last, frozen.

Numerically equal to diffusers' ``AutoencoderKLWan`` (and Wan's ``WanVAE_``), computed as one
full-sequence jitted pass instead of the reference's chunked, cached loop (see ``vae_blocks``).

Public forward::

    mean  = WanVAE(cfg).apply(variables, video, method="encode")    # [B, 1+(T-1)/4, H/8, W/8, 16]
    video = WanVAE(cfg).apply(variables, latents, method="decode")  # [B, 1+4(T-1), 8h, 8w, 3]

* ``video``: RGB in [-1, 1], ``[B, T, H, W, 3]`` with ``T = 1 + 4k`` and ``H, W`` multiples of 8.
* ``encode`` returns the posterior mean (no sampling), fp32, *un-normalised*; the DiT works in
  ``normalize(mean)`` (per-channel published statistics) and decoding takes ``denormalize(z)``.
* ``decode`` clamps to [-1, 1] (as diffusers does), fp32.

Frozen use: parameters are bf16 by default (``param_dtype``), compute in ``dtype``; keep the
variables out of the optimizer (the VAE has no trainable role).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.compile_cache import FAST_COMPILE
from agra_jax.config.errors import ConfigError
from agra_jax.models.vae_blocks import Decoder, Encoder, causal_conv3d

F32 = jnp.float32

# Published Wan2.1 latent statistics (diffusers AutoencoderKLWan defaults == cosmos WanVAE).
LATENTS_MEAN = (
    -0.7571, -0.7089, -0.9113, 0.1075, -0.1745, 0.9653, -0.1517, 1.5508,
    0.4134, -0.0715, 0.5517, -0.3632, -0.1922, -0.9497, 0.2503, -0.2921,
)  # fmt: skip
LATENTS_STD = (
    2.8184, 1.4541, 2.3275, 2.6558, 1.2196, 1.7708, 2.6052, 2.0743,
    3.2687, 2.1526, 2.8652, 1.5579, 1.6382, 1.1253, 2.8251, 1.9160,
)  # fmt: skip

_DTYPES = ("float32", "bfloat16")


def pixels_to_unit(video):
    """uint8 pixels ``[..., 3]`` -> float32 in ``[-1, 1]`` (the VAE's input); numpy in, numpy out; jax, jax."""
    return video.astype("float32") / 127.5 - 1.0


def unit_to_pixels(video: jax.Array) -> jax.Array:
    """``decode``'s output in ``[-1, 1]`` -> uint8 pixels (rounded)."""
    return jnp.round((video + 1.0) * 127.5).astype(jnp.uint8)


def normalize(mean: jax.Array) -> jax.Array:
    """Posterior mean ``[..., 16]`` -> DiT latent ``(mean - latents_mean) / latents_std`` (fp32)."""
    _check_channels(mean.shape, "normalize")
    return (mean.astype(F32) - jnp.asarray(LATENTS_MEAN, F32)) / jnp.asarray(LATENTS_STD, F32)


def denormalize(z: jax.Array) -> jax.Array:
    """DiT latent ``[..., 16]`` -> VAE latent ``z * latents_std + latents_mean`` (fp32), for ``decode``."""
    _check_channels(z.shape, "denormalize")
    return z.astype(F32) * jnp.asarray(LATENTS_STD, F32) + jnp.asarray(LATENTS_MEAN, F32)


def _check_channels(shape: tuple[int, ...], who: str) -> None:
    if not shape or shape[-1] != len(LATENTS_MEAN):
        raise ConfigError(f"{who}: latents must have {len(LATENTS_MEAN)} channels last, got shape {tuple(shape)}")


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    """Wan2.1 VAE architecture (diffusers ``AutoencoderKLWan`` config names in comments).

    ``temporal_downsample`` is diffusers' ``temperal_downsample`` (one flag per down-sampler); the
    decoder uses it reversed. Attention is only in the mid blocks (``attn_scales = []``).
    """

    base_dim: int = 96
    z_dim: int = 16
    dim_mult: tuple[int, ...] = (1, 2, 4, 4)
    num_res_blocks: int = 2
    temporal_downsample: tuple[bool, ...] = (False, True, True)  # temperal_downsample
    param_dtype: str = "bfloat16"  # frozen weights are stored in bf16 by default
    dtype: str = "bfloat16"  # compute dtype; norms' statistics are fp32 either way

    @property
    def spatial_compression(self) -> int:
        return 2 ** (len(self.dim_mult) - 1)

    @property
    def temporal_compression(self) -> int:
        return 2 ** sum(bool(t) for t in self.temporal_downsample)

    def validate(self) -> VAEConfig:
        def fail(field: str, why: str):
            raise ConfigError(f"VAEConfig.{field}: {why}")

        for field in ("base_dim", "z_dim", "num_res_blocks"):
            if getattr(self, field) <= 0:
                fail(field, f"must be positive, got {getattr(self, field)}")
        if not self.dim_mult or min(self.dim_mult) <= 0:
            fail("dim_mult", f"must be a non-empty tuple of positive ints, got {self.dim_mult}")
        if len(self.temporal_downsample) != len(self.dim_mult) - 1:
            fail(
                "temporal_downsample",
                f"needs one flag per down-sampler (len(dim_mult) - 1 = {len(self.dim_mult) - 1}), "
                f"got {len(self.temporal_downsample)}",
            )
        odd = [m for m in self.dim_mult[1:] if (self.base_dim * m) % 2]
        if odd:
            fail("base_dim", f"base_dim * dim_mult must be even (up-samplers halve the width), got {self.base_dim}")
        for field in ("param_dtype", "dtype"):
            if getattr(self, field) not in _DTYPES:
                fail(field, f"must be one of {_DTYPES}, got {getattr(self, field)!r}")
        return self

    def replace(self, **changes: Any) -> VAEConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"VAEConfig has no field(s) {sorted(unknown)}")
        for key in ("dim_mult", "temporal_downsample"):
            if key in changes:
                changes[key] = tuple(changes[key])
        return dataclasses.replace(self, **changes).validate()

    # shapes -------------------------------------------------------------------------------------
    def latent_shape(self, video_shape: tuple[int, ...]) -> tuple[int, ...]:
        """Check ``[B, T, H, W, 3]`` pixels; return the latent shape ``[B, 1 + (T-1)/4, H/8, W/8, z_dim]``."""
        if len(video_shape) != 5 or video_shape[-1] != 3:
            raise ConfigError(f"WanVAE.encode: video must be [B, T, H, W, 3] RGB, got shape {tuple(video_shape)}")
        b, t, h, w, _ = video_shape
        tc, sc = self.temporal_compression, self.spatial_compression
        if t < 1 or (t - 1) % tc:
            accepted = ", ".join(str(1 + tc * k) for k in range(6))
            raise ConfigError(f"WanVAE.encode: got T={t} frames; accepted frame counts are 1 + {tc}k ({accepted}, ...)")
        if h % sc or w % sc:
            raise ConfigError(f"WanVAE.encode: H={h}, W={w} must be multiples of {sc} (spatial compression)")
        return (b, 1 + (t - 1) // tc, h // sc, w // sc, self.z_dim)

    def video_shape(self, latent_shape: tuple[int, ...]) -> tuple[int, ...]:
        """Check ``[B, T, h, w, z_dim]`` latents; return the pixel shape ``[B, 1 + 4(T-1), 8h, 8w, 3]``."""
        if len(latent_shape) != 5 or latent_shape[-1] != self.z_dim or latent_shape[1] < 1:
            raise ConfigError(
                f"WanVAE.decode: latents must be [B, T>=1, h, w, {self.z_dim}] (VAEConfig.z_dim), "
                f"got shape {tuple(latent_shape)}"
            )
        b, t, h, w, _ = latent_shape
        sc = self.spatial_compression
        return (b, 1 + self.temporal_compression * (t - 1), h * sc, w * sc, 3)

    # diffusers config.json <-> ours -------------------------------------------------------------
    @classmethod
    def from_diffusers(cls, cfg: dict[str, Any], **overrides: Any) -> VAEConfig:
        """Build from an ``AutoencoderKLWan`` ``config.json``; Wan2.2 / patched variants are refused."""
        unsupported = {
            "attn_scales": (cfg.get("attn_scales") or []) != [],
            "is_residual": bool(cfg.get("is_residual", False)),
            "patch_size": cfg.get("patch_size") is not None,
            "decoder_base_dim": cfg.get("decoder_base_dim") not in (None, cfg.get("base_dim", 96)),
            "in_channels": cfg.get("in_channels", 3) != 3,
            "out_channels": cfg.get("out_channels", 3) != 3,
        }
        bad = [k for k, v in unsupported.items() if v]
        if bad:
            raise ConfigError(
                f"config.json {', '.join(f'{k}={cfg.get(k)!r}' for k in bad)}: only the Wan2.1 VAE "
                "(RGB, no patching, no residual down/up blocks, mid-block attention only) is supported"
            )
        kwargs = dict(
            base_dim=cfg.get("base_dim", 96),
            z_dim=cfg.get("z_dim", 16),
            dim_mult=tuple(cfg.get("dim_mult", (1, 2, 4, 4))),
            num_res_blocks=cfg.get("num_res_blocks", 2),
            temporal_downsample=tuple(bool(t) for t in cfg.get("temperal_downsample", (False, True, True))),
        )
        kwargs.update(overrides)
        return cls().replace(**kwargs)

    def to_diffusers(self) -> dict[str, Any]:
        return {
            "_class_name": "AutoencoderKLWan",
            "base_dim": self.base_dim,
            "z_dim": self.z_dim,
            "dim_mult": list(self.dim_mult),
            "num_res_blocks": self.num_res_blocks,
            "attn_scales": [],
            "temperal_downsample": list(self.temporal_downsample),
            "dropout": 0.0,
            "latents_mean": list(LATENTS_MEAN),
            "latents_std": list(LATENTS_STD),
        }


PRESETS: dict[str, VAEConfig] = {
    "wan2.1": VAEConfig(),
    # Same block structure (4 stages, 2 res blocks, temporal x4, spatial x8) at 1/6 of the width.
    "tiny": VAEConfig(base_dim=16),
    # The CPU demo's random frozen tokenizer: same blocks at 1/24 of the width (XLA CPU convs are slow).
    "micro": VAEConfig(base_dim=4),
}


def vae_config(name: str, **overrides: Any) -> VAEConfig:
    if name not in PRESETS:
        raise ConfigError(f"VAE preset {name!r} unknown; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides)


class WanVAE(nn.Module):
    """Encoder + ``quant_conv`` (posterior mean) and ``post_quant_conv`` + decoder; see the module docstring."""

    cfg: VAEConfig

    def setup(self) -> None:
        cfg = self.cfg
        kw = dict(dtype=jnp.dtype(cfg.dtype), param_dtype=jnp.dtype(cfg.param_dtype))
        self.encoder = Encoder(
            cfg.base_dim, cfg.z_dim, tuple(cfg.dim_mult), cfg.num_res_blocks, tuple(cfg.temporal_downsample), **kw
        )
        self.quant_conv = causal_conv3d(2 * cfg.z_dim, (1, 1, 1), **kw)
        self.post_quant_conv = causal_conv3d(cfg.z_dim, (1, 1, 1), **kw)
        self.decoder = Decoder(
            cfg.base_dim, tuple(cfg.dim_mult), cfg.num_res_blocks, tuple(cfg.temporal_downsample)[::-1], **kw
        )

    def encode(self, video: jax.Array) -> jax.Array:
        """``[B, 1+4k, H, W, 3]`` in [-1, 1] -> posterior mean ``[B, 1+k, H/8, W/8, z_dim]`` (fp32)."""
        self.cfg.latent_shape(video.shape)
        moments = self.quant_conv(self.encoder(video.astype(self.cfg.dtype)))
        return moments[..., : self.cfg.z_dim].astype(F32)

    def decode(self, latents: jax.Array) -> jax.Array:
        """``[B, T, h, w, z_dim]`` (un-normalised) -> video ``[B, 1+4(T-1), 8h, 8w, 3]`` clamped to [-1, 1]."""
        self.cfg.video_shape(latents.shape)
        video = self.decoder(self.post_quant_conv(latents.astype(self.cfg.dtype)))
        return jnp.clip(video.astype(F32), -1.0, 1.0)

    def __call__(self, video: jax.Array) -> jax.Array:
        """Reconstruction ``decode(encode(video))``."""
        return self.decode(self.encode(video))


def _init_video(cfg: VAEConfig) -> jax.Array:
    # 1 + T_c frames so that every temporal conv (which frame 0 skips) is created.
    sc = cfg.spatial_compression
    return jnp.zeros((1, 1 + cfg.temporal_compression, sc, sc, 3), F32)


def init_vae(cfg: VAEConfig, rng: jax.Array) -> tuple[WanVAE, dict]:
    """Random parameters (Flax default initialisers) from a minimal dummy clip (a one-shot program:
    compiled without backend optimisation)."""
    model, video = WanVAE(cfg.validate()), _init_video(cfg)
    init = jax.jit(model.init)
    if isinstance(rng, jax.core.Tracer):  # inside jit / eval_shape: nested jits take no compiler options
        return model, init(rng, video)
    return model, init.lower(rng, video).compile(FAST_COMPILE)(rng, video)


def abstract_params(cfg: VAEConfig) -> dict:
    """Parameter shapes/dtypes via ``jax.eval_shape`` (nothing allocated)."""
    model = WanVAE(cfg.validate())
    return jax.eval_shape(model.init, jax.random.PRNGKey(0), _init_video(cfg))["params"]


def count_params(cfg: VAEConfig) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(abstract_params(cfg)))
