"""AGRA target specs in training: frozen DINOv2 / SigLIP features, or ground-truth segmentation maps
(read by :mod:`agra_jax.data.segmentation`, which documents that target).
"""

from __future__ import annotations

import dataclasses

from agra_jax.config.errors import ConfigError
from agra_jax.models.target_encoder_config import TargetEncoderConfig, dinov2_config, siglip_config
from agra_jax.models.target_encoders import VisionTransformer
from agra_jax.training import flops as flops_lib

KINDS = ("dinov2", "siglip", "segmentation")
# ``target.size=""``: the model the paper names for the kind (DINOv2 ViT-L/14; SigLIP so400m, 1152 wide)
DEFAULT_SIZE = {"dinov2": "l", "siglip": "siglip-so400m-patch14-384"}


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    kind: str
    dim: int
    encoder: TargetEncoderConfig | None = None
    instructed_weight: float = 0.0  # segmentation only, see the module docstring

    @staticmethod
    def from_config(target_cfg, wam_cfg) -> TargetSpec:
        kind = target_cfg.kind or wam_cfg.target_encoder  # "": the variant's target encoder
        if kind not in KINDS:
            raise ConfigError(f"target.kind={kind!r} unknown; choose one of {KINDS}")
        weight = float(target_cfg.get("instructed_weight", 0.0))
        if weight < 0 or (weight > 0 and kind != "segmentation"):
            raise ConfigError(f"target.instructed_weight={weight}: needs >= 0, and > 0 only with kind='segmentation'")
        if kind == "segmentation":
            # imported here: the toy world's classes import agra_jax.toyworld (PIL, PyAV), not needed by other kinds
            from agra_jax.data.segmentation import INSTRUCTED_BOX, NUM_CLASSES

            needed = INSTRUCTED_BOX + 1 if weight > 0 else NUM_CLASSES
            if wam_cfg.target_dim < needed:
                raise ConfigError(
                    f"target.kind='segmentation' needs model target_dim >= {needed} (the toy world's {NUM_CLASSES}"
                    f" classes{' + the instructed object and box' if weight else ''}); got {wam_cfg.target_dim}"
                )
            return TargetSpec(kind, wam_cfg.target_dim, instructed_weight=weight)
        size = target_cfg.size or DEFAULT_SIZE[kind]
        side = int(target_cfg.image_size)
        common = dict(
            image_size=(side, side),
            dtype=target_cfg.dtype,
            param_dtype=target_cfg.dtype,
            attention_impl=wam_cfg.video.attention_impl,  # model.attention_impl: every attention of the step
        )
        if kind == "dinov2":
            if size == "tiny":  # CPU demo/test size, random init
                d = wam_cfg.target_dim
                enc = dinov2_config(
                    "s",
                    registers=target_cfg.registers,
                    source=target_cfg.source,
                    hidden_size=d,
                    num_layers=2,
                    num_heads=2,
                    mlp_dim=2 * d,
                    patch_size=8,
                    pos_grid=8,
                    **common,
                )
            else:
                enc = dinov2_config(size, target_cfg.registers, target_cfg.source, **common)
        else:
            enc = siglip_config(size, **common)
        if enc.hidden_size != wam_cfg.target_dim:
            raise ConfigError(
                f"target encoder width {enc.hidden_size} (target.kind={kind}, target.size={size}) != "
                f"the AGRA projector output (WAMConfig.target_dim={wam_cfg.target_dim}); pick matching variants"
            )
        return TargetSpec(kind, enc.hidden_size, enc)

    def module(self) -> VisionTransformer:
        return VisionTransformer(self.encoder)

    def forward_flops(self, latent_frames: int) -> float:
        e = self.encoder
        gh, gw = e.patch_grid(*e.image_size)
        n = gh * gw + e.num_prefix_tokens
        layer = flops_lib.transformer_layer(n, e.hidden_size, int(e.mlp_dim * (1.5 if e.ffn == "swiglu" else 1)))
        patch = flops_lib.linear(gh * gw, 3 * e.patch_size**2, e.hidden_size)
        return float(latent_frames * (e.num_layers * layer + patch))
