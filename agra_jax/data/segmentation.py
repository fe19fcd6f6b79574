"""Ground-truth segmentation targets: the toy world's class maps as the AGRA target.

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

import functools
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.config.errors import ConfigError
from agra_jax.toyworld.lerobot_writer import read_scenes
from agra_jax.toyworld.world import CLASSES, INSTANCE_CONTAINER0, INSTANCE_OBJECT0

NUM_CLASSES = len(CLASSES)
# Class ids of the instruction-dependent segmentation target, after the renderer's classes.
INSTRUCTED_OBJECT, INSTRUCTED_BOX = NUM_CLASSES, NUM_CLASSES + 1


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
