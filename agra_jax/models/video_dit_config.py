"""Typed configuration of the Cosmos-Predict2.5 video DiT, its presets and its validation."""

from __future__ import annotations

import dataclasses
from typing import Any

from agra_jax.config.errors import ConfigError
from agra_jax.models.layers import ATTENTION_IMPLS, REMAT_POLICIES


@dataclasses.dataclass(frozen=True)
class VideoDiTConfig:
    """Cosmos-Predict2.5 DiT (``MinimalV1LVGDiT`` / diffusers ``CosmosTransformer3DModel``).

    Defaults are the released 2B network. ``latent_channels`` is the VAE latent width (16); the
    patch embedding sees ``latent_channels + condition_mask_channel + padding_mask_channel``.
    """

    num_layers: int = 28
    num_heads: int = 16
    head_dim: int = 128
    mlp_ratio: float = 4.0
    latent_channels: int = 16
    out_channels: int = 16
    condition_mask_channel: bool = True
    padding_mask_channel: bool = True
    patch_size: tuple[int, int, int] = (1, 2, 2)
    adaln_lora_dim: int = 256
    text_dim: int = 1024  # cross-attention K/V input width (after the projection)
    use_crossattn_projection: bool = True
    text_in_dim: int = 100352  # Cosmos-Reason1 embedding width fed to the projection
    max_size: tuple[int, int, int] = (128, 240, 240)  # latent (T, H, W) limits
    rope_scale: tuple[float, float, float] = (1.0, 3.0, 3.0)  # (t, h, w) NTK extrapolation ratios
    qk_norm_eps: float = 1e-6  # NVIDIA original (TE); diffusers uses 1e-5
    norm_eps: float = 1e-6
    dtype: str = "float32"  # compute dtype: float32 | bfloat16
    remat: str = "none"  # one of layers.REMAT_POLICIES
    attention_impl: str = "xla"  # xla | cudnn | splash | auto (agra_jax.models.layers.attention)
    scan_unroll: int = 1  # layers per iteration of the layer scan (num_layers: straight-line code)

    @property
    def hidden_size(self) -> int:
        return self.num_heads * self.head_dim

    @property
    def patch_in_features(self) -> int:
        channels = self.latent_channels + int(self.condition_mask_channel) + int(self.padding_mask_channel)
        pt, ph, pw = self.patch_size
        return channels * pt * ph * pw

    @property
    def max_grid(self) -> tuple[int, int, int]:
        return tuple(m // p for m, p in zip(self.max_size, self.patch_size, strict=True))

    def validate(self) -> VideoDiTConfig:
        def fail(field: str, why: str):
            raise ConfigError(f"VideoDiTConfig.{field}: {why}")

        for field in ("num_layers", "num_heads", "head_dim", "latent_channels", "out_channels", "text_dim"):
            if getattr(self, field) <= 0:
                fail(field, f"must be positive, got {getattr(self, field)}")
        if self.head_dim // 6 * 2 <= 2:
            fail("head_dim", f"{self.head_dim} too small for the 3-D RoPE split (needs >= 12)")
        if self.head_dim % 2:
            fail("head_dim", f"must be even for RoPE, got {self.head_dim}")
        if len(self.patch_size) != 3 or min(self.patch_size) < 1:
            fail("patch_size", f"must be three positive ints (t, h, w), got {self.patch_size}")
        if self.dtype not in ("float32", "bfloat16"):
            fail("dtype", f"must be 'float32' or 'bfloat16', got {self.dtype!r}")
        if self.remat not in REMAT_POLICIES:
            fail("remat", f"{self.remat!r} unknown; choose one of {REMAT_POLICIES}")
        if self.attention_impl not in ATTENTION_IMPLS:
            fail("attention_impl", f"{self.attention_impl!r}: use one of {ATTENTION_IMPLS}")
        if not 1 <= self.scan_unroll <= self.num_layers:
            fail("scan_unroll", f"must be in [1, num_layers={self.num_layers}], got {self.scan_unroll}")
        if self.adaln_lora_dim <= 0:
            fail("adaln_lora_dim", "must be positive (Cosmos-Predict2.5 always uses adaLN-LoRA)")
        return self

    def validate_input(self, latent_shape: tuple[int, ...]) -> tuple[int, int, int]:
        """Check ``[B, T, H, W, C]`` latents against the config; returns the token grid (t, h, w)."""
        if len(latent_shape) != 5:
            raise ConfigError(f"latents must be [B, T, H, W, C], got shape {latent_shape}")
        _, t, h, w, c = latent_shape
        if c != self.latent_channels:
            raise ConfigError(f"latents have {c} channels but VideoDiTConfig.latent_channels = {self.latent_channels}")
        grid = []
        for size, patch, limit, axis, i in zip((t, h, w), self.patch_size, self.max_grid, "THW", range(3), strict=True):
            if size % patch:
                raise ConfigError(f"latent {axis}={size} is not divisible by VideoDiTConfig.patch_size[{i}]={patch}")
            if size // patch > limit:
                raise ConfigError(
                    f"latent {axis}={size}: {axis}/patch = {size // patch} exceeds the RoPE table "
                    f"(VideoDiTConfig.max_size[{i}]/patch = {limit})"
                )
            grid.append(size // patch)
        return tuple(grid)

    def replace(self, **changes: Any) -> VideoDiTConfig:
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise ConfigError(f"VideoDiTConfig has no field(s) {sorted(unknown)}")
        return dataclasses.replace(self, **changes).validate()

    # diffusers config.json <-> ours -------------------------------------------------------------
    @classmethod
    def from_diffusers(cls, cfg: dict[str, Any], **overrides: Any) -> VideoDiTConfig:
        if cfg.get("extra_pos_embed_type") not in (None, "none"):
            raise ConfigError(
                f"config.json extra_pos_embed_type={cfg['extra_pos_embed_type']!r}: Cosmos-Predict2.5 has no learnable "
                "position embedding (this looks like a Cosmos 1.0 checkpoint)"
            )
        if cfg.get("img_context_dim_in"):
            raise ConfigError(
                "config.json img_context_dim_in is set: image-context (Transfer) variants are not supported"
            )
        out_channels = cfg.get("out_channels", 16)
        in_channels = cfg.get("in_channels", 17)
        if in_channels - out_channels not in (0, 1):
            raise ConfigError(
                f"config.json in_channels={in_channels} vs out_channels={out_channels}: expected +0 or +1"
            )
        kwargs = dict(
            num_layers=cfg.get("num_layers", 28),
            num_heads=cfg.get("num_attention_heads", 16),
            head_dim=cfg.get("attention_head_dim", 128),
            mlp_ratio=cfg.get("mlp_ratio", 4.0),
            latent_channels=out_channels,
            out_channels=out_channels,
            condition_mask_channel=in_channels - out_channels == 1,
            padding_mask_channel=cfg.get("concat_padding_mask", True),
            patch_size=tuple(cfg.get("patch_size", (1, 2, 2))),
            adaln_lora_dim=cfg.get("adaln_lora_dim", 256),
            text_dim=cfg.get("text_embed_dim", 1024),
            use_crossattn_projection=cfg.get("use_crossattn_projection", False),
            text_in_dim=cfg.get("crossattn_proj_in_channels", 1024),
            max_size=tuple(cfg.get("max_size", (128, 240, 240))),
            rope_scale=tuple(cfg.get("rope_scale", (1.0, 3.0, 3.0))),
        )
        kwargs.update(overrides)
        return cls(**kwargs).validate()

    def to_diffusers(self) -> dict[str, Any]:
        return {
            "_class_name": "CosmosTransformer3DModel",
            "in_channels": self.latent_channels + int(self.condition_mask_channel),
            "out_channels": self.out_channels,
            "num_attention_heads": self.num_heads,
            "attention_head_dim": self.head_dim,
            "num_layers": self.num_layers,
            "mlp_ratio": self.mlp_ratio,
            "text_embed_dim": self.text_dim,
            "adaln_lora_dim": self.adaln_lora_dim,
            "max_size": list(self.max_size),
            "patch_size": list(self.patch_size),
            "rope_scale": list(self.rope_scale),
            "concat_padding_mask": self.padding_mask_channel,
            "extra_pos_embed_type": None,
            "use_crossattn_projection": self.use_crossattn_projection,
            "crossattn_proj_in_channels": self.text_in_dim,
            "encoder_hidden_states_channels": self.text_dim,
        }


PRESETS: dict[str, VideoDiTConfig] = {
    "cosmos_2b": VideoDiTConfig(),
    "cosmos_14b": VideoDiTConfig(num_layers=36, num_heads=40),
    # Small enough for CPU tests and the demo; keeps every structural feature.
    "tiny": VideoDiTConfig(
        num_layers=4,
        num_heads=2,
        head_dim=24,
        adaln_lora_dim=16,
        text_dim=32,
        text_in_dim=48,
        max_size=(16, 64, 64),
    ),
}


def video_dit_config(name: str, **overrides: Any) -> VideoDiTConfig:
    if name not in PRESETS:
        raise ConfigError(f"video DiT preset {name!r} unknown; choose one of {sorted(PRESETS)}")
    return PRESETS[name].replace(**overrides)
