"""AGRA targets in training: frozen DINOv2 / SigLIP features, or the toy world's segmentation maps.

``segmentation``: the renderer's class map of each latent frame's first pixel frame, one-hot over the
classes and average-pooled to the video token grid -> ``[B, T', h, w, C]`` class fractions. It is the
perfectly semantic target (the upper bound of what a foundation encoder can offer) and exists only
for datasets that ship ground-truth maps (the toy world's ``toyworld/masks/episode_*.npz``).
With ``target.instructed_weight = w > 0`` the instructed object's and the instructed box's pixels (from the
instance map and the episode's scene) become classes of their own (:data:`INSTRUCTED_OBJECT`,
:data:`INSTRUCTED_BOX`) whose fractions are scaled by ``w``: an instruction-dependent target, what the toy
world's video pretraining aligns to so that its micro Cosmos grounds the text as Cosmos does at layer 8 (the paper's
text-to-video cross-attention figure).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models.target_encoder_config import TargetEncoderConfig, dinov2_config, siglip_config
from agra_jax.models.target_encoders import VisionTransformer
from agra_jax.models.video_dit_config import ConfigError
from agra_jax.toyworld.world import CLASSES, INSTANCE_CONTAINER0, INSTANCE_OBJECT0
from agra_jax.training import flops as flops_lib

KINDS = ("dinov2", "siglip", "segmentation")
# Class ids of the instruction-dependent segmentation target, after the renderer's classes.
INSTRUCTED_OBJECT, INSTRUCTED_BOX = len(CLASSES), len(CLASSES) + 1


@dataclasses.dataclass(frozen=True)
class TargetSpec:
    kind: str
    dim: int
    encoder: TargetEncoderConfig | None = None
    instructed_weight: float = 0.0  # segmentation only, see the module docstring

    @staticmethod
    def from_config(target_cfg, wam_cfg) -> TargetSpec:
        kind = target_cfg.kind
        if kind not in KINDS:
            raise ConfigError(f"target.kind={kind!r} unknown; choose one of {KINDS}")
        weight = float(target_cfg.get("instructed_weight", 0.0))
        if weight < 0 or (weight > 0 and kind != "segmentation"):
            raise ConfigError(f"target.instructed_weight={weight}: needs >= 0, and > 0 only with kind='segmentation'")
        if kind == "segmentation":
            needed = INSTRUCTED_BOX + 1 if weight > 0 else len(CLASSES)
            if wam_cfg.target_dim < needed:
                raise ConfigError(
                    f"target.kind='segmentation' needs model target_dim >= {needed} (the toy world's {len(CLASSES)}"
                    f" classes{' + the instructed object and box' if weight else ''}); got {wam_cfg.target_dim}"
                )
            return TargetSpec(kind, wam_cfg.target_dim, instructed_weight=weight)
        side = int(target_cfg.image_size)
        common = dict(image_size=(side, side), dtype=target_cfg.dtype, param_dtype=target_cfg.dtype)
        if kind == "dinov2":
            if target_cfg.size == "tiny":  # CPU demo/test size, random init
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
                enc = dinov2_config(target_cfg.size, target_cfg.registers, target_cfg.source, **common)
        else:
            enc = siglip_config(target_cfg.size, **common)
        if enc.hidden_size != wam_cfg.target_dim:
            raise ConfigError(
                f"target encoder width {enc.hidden_size} (target.kind={kind}, target.size={target_cfg.size}) != "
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


def segmentation_targets(
    classes: jax.Array, num_classes: int, grid: tuple[int, int], instructed_weight: float = 0.0
) -> jax.Array:
    """uint8 class maps ``[B, T', H, W]`` -> stop_gradient class fractions ``[B, T', gh, gw, num_classes]``;
    with ``instructed_weight > 0`` the :data:`INSTRUCTED_OBJECT` / :data:`INSTRUCTED_BOX` fractions are scaled by it."""
    b, t, h, w = classes.shape
    gh, gw = grid
    if h % gh or w % gw:
        raise ValueError(f"class maps {h}x{w} are not a multiple of the token grid {gh}x{gw}")
    onehot = jax.nn.one_hot(classes.astype(jnp.int32), num_classes, dtype=jnp.float32)
    pooled = onehot.reshape(b, t, gh, h // gh, gw, w // gw, num_classes).mean(axis=(3, 5))
    if instructed_weight > 0:
        instructed = jnp.array([INSTRUCTED_OBJECT, INSTRUCTED_BOX])
        pooled = pooled * jnp.ones((num_classes,), jnp.float32).at[instructed].set(instructed_weight)
    return jax.lax.stop_gradient(pooled)


def mark_instructed(class_map: np.ndarray, instance_map: np.ndarray, target_object: int, target_box: int) -> np.ndarray:
    """The class map with the instructed object's / box's pixels (instance map) set to
    :data:`INSTRUCTED_OBJECT` / :data:`INSTRUCTED_BOX`; uint8 ``[..., H, W]``."""
    out = np.array(class_map, np.uint8)
    out[instance_map == INSTANCE_CONTAINER0 + target_box] = INSTRUCTED_BOX
    out[instance_map == INSTANCE_OBJECT0 + target_object] = INSTRUCTED_OBJECT  # an object over a box wins
    return out


class SegmentationIterator:
    """Wraps a batch iterator and adds ``target_classes`` ``[B, T', H, W]`` (uint8) from the toy world's
    mask side files, for pixel frames ``frame_index + offsets`` (clamped to the episode's last frame, as
    the window pads). Its position is the inner iterator's, so checkpoints restore it exactly."""

    def __init__(self, inner, data_config, offsets: np.ndarray, instructed: bool = False):
        if len(data_config.sources) != 1 or data_config.sources[0].format != "lerobot":
            raise ConfigError("target.kind='segmentation' needs exactly one toy-world LeRobot source in data.sources")
        self.inner, self.offsets = inner, np.asarray(offsets)
        self.root = data_config.sources[0].path
        self.size = tuple(data_config.image_size)
        info = os.path.join(self.root, "toyworld", "info.json")
        if not os.path.exists(info):
            raise ConfigError(
                f"target.kind='segmentation': {self.root} has no toyworld/info.json (not a toy-world set)"
            )
        self.scenes = None  # {episode: Scene}, read once, when the instructed object and box are marked
        if instructed:
            from agra_jax.toyworld.lerobot_writer import read_scenes

            self.scenes = read_scenes(self.root)

    @functools.lru_cache(maxsize=512)  # noqa: B019 (one iterator per process; bounded)
    def _classes(self, episode: int) -> np.ndarray:
        path = os.path.join(self.root, "toyworld", "masks", f"episode_{episode:06d}.npz")
        try:
            with np.load(path) as z:
                maps = z["class_map"]
                if self.scenes is not None:
                    if episode not in self.scenes:
                        raise ConfigError(f"{self.root}/toyworld/episodes.jsonl: no scene for episode {episode}")
                    scene = self.scenes[episode]
                    maps = mark_instructed(maps, z["instance_map"], scene.target_object, scene.target_container)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"segmentation target: {path} missing for episode {episode}") from err
        if tuple(maps.shape[1:]) != self.size:
            raise ConfigError(f"{path}: class maps {maps.shape[1:]} differ from data.image_size {self.size}")
        return maps

    def __iter__(self):
        return self

    def __next__(self) -> dict:
        batch = next(self.inner)
        out = []
        for ep, start in zip(batch["episode_index"], batch["frame_index"], strict=True):
            maps = self._classes(int(ep))
            idx = np.minimum(int(start) + self.offsets, len(maps) - 1)
            out.append(maps[idx])
        batch["target_classes"] = np.stack(out).astype(np.uint8)
        return batch

    def get_state(self) -> bytes:
        return json.dumps(self.inner.get_state()).encode()

    def set_state(self, state: bytes) -> None:
        self.inner.set_state(json.loads(state))

    def start_prefetch(self) -> None:
        getattr(self.inner, "start_prefetch", lambda: None)()
