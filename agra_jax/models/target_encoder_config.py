"""Typed configuration and presets of the frozen target encoders (DINOv2, SigLIP / SigLIP2 towers).

DINOv2 presets follow ``dinov2/hub/backbones.py`` (ViT-S/B/L/g, patch 14, 518 px = 37x37 position grid,
``_reg`` variants with 4 registers). SigLIP presets follow the HF hub configs of the fixed-resolution
checkpoints (SigLIP2 fixed-resolution checkpoints use the same ``SiglipVisionModel`` layout).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax.numpy as jnp

from agra_jax.config.errors import ConfigError
from agra_jax.models.layers import ATTENTION_IMPLS
from agra_jax.models.vit_resize import POS_RESIZE_RULES

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)
FAMILIES = ("dinov2", "siglip")
DTYPES = ("float32", "bfloat16")


@dataclasses.dataclass(frozen=True)
class TargetEncoderConfig:
    """A pre-norm ViT: DINOv2 (CLS, optional registers, LayerScale, exact GELU or SwiGLU) or SigLIP
    (no CLS, tanh-GELU, optional MAP pooling head).

    ``mlp_dim`` is the FFN hidden width (for ``ffn="swiglu"`` the gated width: 4096 for ViT-g).
    ``pos_grid`` is the side ``M`` of the learned position-embedding grid. ``pos_resize`` is the rule
    that resizes it to other inputs (see :func:`agra_jax.models.vit_resize.resize_pos_grid`); it must
    follow where the weights came from: ``"offset"`` official plain DINOv2, ``"antialias"`` DINOv2
    with registers (official and HF), ``"size"`` HF ``Dinov2Model`` and SigLIP.
    ``image_size`` is the encoder input (H, W) that :func:`preprocess` resizes frames to.
    Weights are frozen and stored in ``param_dtype`` (bf16 by default); ``dtype`` is the compute dtype.
    """

    family: str = "dinov2"
    hidden_size: int = 1024
    num_layers: int = 24
    num_heads: int = 16
    mlp_dim: int = 4096
    ffn: str = "mlp"  # mlp | swiglu
    patch_size: int = 14
    pos_grid: int = 37
    num_registers: int = 0
    layer_norm_eps: float = 1e-6
    pos_resize: str = "offset"
    use_head: bool = False  # SigLIP MAP pooling head (``pooler_output``)
    image_size: tuple[int, int] = (448, 448)
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    dtype: str = "bfloat16"
    param_dtype: str = "bfloat16"
    attention_impl: str = "xla"  # xla | cudnn | splash | auto (agra_jax.models.layers.attention)

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def has_cls(self) -> bool:
        return self.family == "dinov2"

    @property
    def num_prefix_tokens(self) -> int:
        return int(self.has_cls) + self.num_registers

    @property
    def compute_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.dtype)

    @property
    def weight_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.param_dtype)

    def patch_grid(self, height: int, width: int) -> tuple[int, int]:
        """Patch grid of a ``height x width`` input. DINOv2 needs multiples of the patch (as the official
        ``PatchEmbed`` asserts); SigLIP's ``padding="valid"`` conv drops the remainder (384 px / 14 -> 27)."""
        p = self.patch_size
        if height < p or width < p or (self.family == "dinov2" and (height % p or width % p)):
            raise ValueError(
                f"{self.family} input {height}x{width} px: height and width must be multiples of "
                f"patch_size={p} (e.g. {max(p, height // p * p)}x{max(p, width // p * p)})"
            )
        return height // p, width // p

    def validate(self) -> TargetEncoderConfig:
        def fail(field: str, why: str):
            raise ConfigError(f"TargetEncoderConfig.{field}: {why}")

        if self.family not in FAMILIES:
            fail("family", f"{self.family!r} unknown; choose one of {FAMILIES}")
        for field in ("hidden_size", "num_layers", "num_heads", "mlp_dim", "patch_size", "pos_grid"):
            if getattr(self, field) <= 0:
                fail(field, f"must be positive, got {getattr(self, field)}")
        if self.hidden_size % self.num_heads:
            fail("num_heads", f"{self.num_heads} does not divide hidden_size={self.hidden_size}")
        if self.ffn not in ("mlp", "swiglu"):
            fail("ffn", f"{self.ffn!r}: use 'mlp' or 'swiglu'")
        if self.num_registers < 0:
            fail("num_registers", f"must be >= 0, got {self.num_registers}")
        if self.family == "siglip":
            if self.num_registers:
                fail("num_registers", "SigLIP towers have no register tokens")
            if self.ffn != "mlp":
                fail("ffn", "SigLIP towers use a GELU MLP")
        elif self.use_head:
            fail("use_head", "only SigLIP towers have a MAP pooling head")
        if self.pos_resize not in POS_RESIZE_RULES:
            fail("pos_resize", f"{self.pos_resize!r} unknown; choose one of {POS_RESIZE_RULES}")
        if len(self.image_size) != 2:
            fail("image_size", f"{self.image_size} must be (H, W)")
        try:
            self.patch_grid(*self.image_size)
        except ValueError as err:
            fail("image_size", str(err))
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            fail("std", f"mean {self.mean} / std {self.std} must be 3 values each, std > 0")
        for field in ("dtype", "param_dtype"):
            if getattr(self, field) not in DTYPES:
                fail(field, f"must be one of {DTYPES}, got {getattr(self, field)!r}")
        if self.attention_impl not in ATTENTION_IMPLS:
            fail("attention_impl", f"{self.attention_impl!r}: use one of {ATTENTION_IMPLS}")
        return self


# name -> (hidden, layers, heads); FFN width 4 D (GELU MLP) or SwiGLU 4096 for g.
DINOV2_SIZES: dict[str, tuple[int, int, int]] = {
    "s": (384, 12, 6),
    "b": (768, 12, 12),
    "l": (1024, 24, 16),
    "g": (1536, 40, 24),
}


def swiglu_hidden(hidden_size: int, mlp_ratio: float = 4.0) -> int:
    """DINOv2 ``SwiGLUFFNFused`` width: ``(int(int(D * ratio) * 2 / 3) + 7) // 8 * 8`` (4096 for D=1536)."""
    return (int(int(hidden_size * mlp_ratio) * 2 / 3) + 7) // 8 * 8


def dinov2_config(size: str = "l", registers: bool = False, source: str = "official", **overrides: Any):
    """DINOv2 ViT-{s,b,l,g}/14 (``registers``: the ``_reg`` model with 4 registers).

    ``source`` picks the position-embedding rule of the weights' origin: ``"official"`` (torch.hub
    ``.pth``: +0.1 offset for plain models) or ``"hf"`` (``Dinov2Model``: ``size=``); register
    models use ``antialias`` in both.
    """
    if size not in DINOV2_SIZES:
        raise ConfigError(f"dinov2 size {size!r} unknown; choose one of {sorted(DINOV2_SIZES)}")
    if source not in ("official", "hf"):
        raise ConfigError(f"dinov2 source {source!r}: use 'official' or 'hf'")
    hidden, layers, heads = DINOV2_SIZES[size]
    swiglu = size == "g"
    rule = "antialias" if registers else ("offset" if source == "official" else "size")
    kwargs: dict[str, Any] = dict(
        family="dinov2",
        hidden_size=hidden,
        num_layers=layers,
        num_heads=heads,
        mlp_dim=swiglu_hidden(hidden) if swiglu else 4 * hidden,
        ffn="swiglu" if swiglu else "mlp",
        num_registers=4 if registers else 0,
        pos_resize=rule,
    )
    kwargs.update(overrides)
    return TargetEncoderConfig(**kwargs).validate()


# HF hub name -> (hidden, layers, heads, mlp, patch, native image side).
SIGLIP_PRESETS: dict[str, tuple[int, int, int, int, int, int]] = {
    "siglip-base-patch16-224": (768, 12, 12, 3072, 16, 224),
    "siglip-large-patch16-384": (1024, 24, 16, 4096, 16, 384),
    "siglip-so400m-patch14-224": (1152, 27, 16, 4304, 14, 224),
    "siglip-so400m-patch14-384": (1152, 27, 16, 4304, 14, 384),
    "siglip2-base-patch16-224": (768, 12, 12, 3072, 16, 224),
    "siglip2-so400m-patch14-384": (1152, 27, 16, 4304, 14, 384),
    "siglip2-so400m-patch16-384": (1152, 27, 16, 4304, 16, 384),
}


def siglip_config(name: str = "siglip-so400m-patch14-384", **overrides: Any) -> TargetEncoderConfig:
    """A SigLIP / SigLIP2 fixed-resolution vision tower; the input defaults to its native resolution."""
    if name not in SIGLIP_PRESETS:
        raise ConfigError(f"siglip preset {name!r} unknown; choose one of {sorted(SIGLIP_PRESETS)}")
    hidden, layers, heads, mlp, patch, side = SIGLIP_PRESETS[name]
    kwargs: dict[str, Any] = dict(
        family="siglip",
        hidden_size=hidden,
        num_layers=layers,
        num_heads=heads,
        mlp_dim=mlp,
        patch_size=patch,
        pos_grid=side // patch,
        pos_resize="size",
        use_head=True,
        image_size=(side, side),
        mean=SIGLIP_MEAN,
        std=SIGLIP_STD,
    )
    kwargs.update(overrides)
    return TargetEncoderConfig(**kwargs).validate()
