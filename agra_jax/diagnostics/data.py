"""Samples for the diagnostics: observations from a dataset plus ground-truth interaction masks.

A sample is a window start ``(episode, t)`` of a LeRobot dataset: the frame at ``t`` (the observation),
the clip ``t + stride j`` (``j < num_frames``, clamped at the episode end, as in training), the raw state
and instruction at ``t``. ``masks [T', H, W]`` are the interaction masks of the first pixel frame of each
latent frame, at the model's image size, from

* the toy world's ground truth (``toyworld/masks/episode_*.npz``, key ``interaction``; there also the instructed
  object's and box's masks from the instance map and the episode's scene, ``Sample.object_masks``), or
* user mask files in a directory: ``episode_{ep:06d}.npz`` (key ``mask`` or ``interaction``; ``[T, H, W]``
  per episode frame or one ``[H, W]`` mask), ``episode_{ep:06d}_frame_{t:06d}.png`` or ``episode_{ep:06d}.png``
  (nonzero pixels are the mask; a PNG applies to every latent frame of the window).
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
from PIL import Image

from agra_jax.data.config import SourceConfig
from agra_jax.data.pipeline import open_source
from agra_jax.data.resize import resize
from agra_jax.models.agra_targets import latent_frame_indices
from agra_jax.models.layers import nearest_resize_indices
from agra_jax.toyworld.lerobot_writer import read_ground_truth, read_scenes
from agra_jax.toyworld.world import INSTANCE_CONTAINER0, INSTANCE_OBJECT0


@dataclasses.dataclass
class Sample:
    image: np.ndarray  # uint8 [H, W, 3] at the model's image size
    clip: np.ndarray  # uint8 [num_frames, H, W, 3]
    state: np.ndarray  # float32 [Ds] raw units
    instruction: str
    embodiment_id: int
    episode_index: int
    frame_index: int
    masks: np.ndarray | None  # bool [T', H, W]
    class_maps: np.ndarray | None  # uint8 [T', H, W] (toy world only)
    # toy world only: bool [T', H, W] masks of the instructed object and box, and the instruction's words that
    # name them (``{"instructed_object": (color, shape), "instructed_box": (color, "box")}``)
    object_masks: dict[str, np.ndarray] | None = None
    object_words: dict[str, tuple[str, ...]] | None = None

    def observation(self) -> dict:
        """The policy observation of this sample (batch of one)."""
        return batch_observation([self])


def batch_observation(samples: list[Sample]) -> dict:
    return {
        "image": np.stack([s.image for s in samples]),
        "state": np.stack([s.state for s in samples]).astype(np.float32),
        "instruction": [s.instruction for s in samples],
        "embodiment_id": np.asarray([s.embodiment_id for s in samples], np.int32),
    }


def checkpoint_workdir(step_dir: str) -> str:
    """``WORKDIR/checkpoints/<step>`` -> ``WORKDIR``."""
    return os.path.dirname(os.path.dirname(os.path.abspath(step_dir)))


def source_config(policy, step_dir: str, data: str | None = None) -> tuple[SourceConfig, int]:
    """The first training source of the checkpoint (``{workdir}`` resolved), or it pointed at ``data``;
    and its embodiment id."""
    sources = policy.config.data.sources
    if not sources:
        raise ValueError("the checkpoint's config has no data.sources; pass --data")
    src = dict(sources[0])
    workdir = checkpoint_workdir(step_dir)
    src["path"] = os.path.abspath(data) if data else src["path"].replace("{workdir}", workdir)
    if not os.path.exists(src["path"]):
        raise FileNotFoundError(f"dataset {src['path']} not found (pass --data=<LeRobot dataset dir>)")
    fields = {f.name for f in dataclasses.fields(SourceConfig)}
    cfg = SourceConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in src.items() if k in fields})
    emb = cfg.embodiment_id if cfg.embodiment_id >= 0 else 0
    if emb not in policy.embodiments:
        raise ValueError(f"embodiment {emb} of {cfg.path} unknown to the policy ({sorted(policy.embodiments)})")
    return cfg, emb


def is_toyworld(path: str) -> bool:
    return os.path.exists(os.path.join(path, "toyworld", "info.json"))


def _resize_mask(mask: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    m = np.asarray(mask) != 0
    if tuple(m.shape[-2:]) == tuple(size):
        return m
    rows, cols = nearest_resize_indices(m.shape[-2], size[0]), nearest_resize_indices(m.shape[-1], size[1])
    return m[..., rows, :][..., cols]


def _user_masks(masks_dir: str, episode: int, frames: np.ndarray, size) -> np.ndarray:
    npz = os.path.join(masks_dir, f"episode_{episode:06d}.npz")
    if os.path.exists(npz):
        with np.load(npz) as z:
            key = "mask" if "mask" in z else "interaction" if "interaction" in z else None
            if key is None:
                raise ValueError(f"{npz}: needs an array 'mask' or 'interaction', has {list(z.keys())}")
            m = z[key]
        if m.ndim == 2:
            m = np.broadcast_to(m, (len(frames), *m.shape))
        elif m.ndim == 3:
            m = m[np.minimum(frames, len(m) - 1)]
        else:
            raise ValueError(f"{npz}: '{key}' must be [H, W] or [T, H, W], got {m.shape}")
        return _resize_mask(m, size)
    for name in (f"episode_{episode:06d}_frame_{int(frames[0]):06d}.png", f"episode_{episode:06d}.png"):
        png = os.path.join(masks_dir, name)
        if os.path.exists(png):
            m = np.asarray(Image.open(png).convert("L"))
            return _resize_mask(np.broadcast_to(m, (len(frames), *m.shape)), size)
    raise FileNotFoundError(
        f"no mask for episode {episode} frame {int(frames[0])} in {masks_dir} (see diagnostics.data)"
    )


def load_samples(
    policy, step_dir: str, *, data: str | None = None, num: int = 4, seed: int = 0, masks: str | None = None
) -> list[Sample]:
    """``num`` seeded window starts of the dataset (distinct episodes first), with masks when available."""
    cfg, emb = source_config(policy, step_dir, data)
    source = open_source(cfg)
    d = policy.config.data
    size = tuple(policy.image_size)
    toy = is_toyworld(cfg.path)
    scenes = read_scenes(cfg.path) if toy and not masks else {}
    offsets = np.arange(d.num_frames) * d.frame_stride
    latent_offsets = latent_frame_indices(d.num_frames) * d.frame_stride
    rng = np.random.default_rng(seed)
    order = rng.permutation(source.num_episodes)
    out = []
    for i in range(num):
        pos = int(order[i % len(order)])
        n = source.length(pos)
        t = int(rng.integers(0, max(n - 1, 1)))
        low = source.low_dim(pos)
        clip_idx = np.minimum(t + offsets, n - 1)
        uniq, inverse = np.unique(clip_idx, return_inverse=True)
        clip = resize(source.frames(pos, uniq), size, policy.resize_mode)[inverse]
        ep = source.episode_index(pos)
        lat_idx = np.minimum(t + latent_offsets, n - 1)
        mask = classes = objects = words = None
        if masks:
            mask = _user_masks(masks, ep, lat_idx, size)
        elif toy:
            gt = read_ground_truth(cfg.path, ep)
            mask = _resize_mask(gt["interaction"][lat_idx], size)
            classes = gt["class_map"][lat_idx]
            if tuple(classes.shape[1:]) != size:
                classes = classes[:, nearest_resize_indices(classes.shape[1], size[0])][
                    :, :, nearest_resize_indices(classes.shape[2], size[1])
                ]
            scene = scenes[int(ep)]
            obj, box = scene.objects[scene.target_object], scene.containers[scene.target_container]
            instances = gt["instance_map"][lat_idx]
            objects = {
                "instructed_object": _resize_mask(instances == INSTANCE_OBJECT0 + scene.target_object, size),
                "instructed_box": _resize_mask(instances == INSTANCE_CONTAINER0 + scene.target_container, size),
            }
            words = {"instructed_object": (obj.color, obj.shape), "instructed_box": (box.color, "box")}
        out.append(
            Sample(
                image=np.ascontiguousarray(clip[0]),
                clip=np.ascontiguousarray(clip),
                state=np.asarray(low.state[t], np.float32),
                instruction=str(low.instruction[t]),
                embodiment_id=emb,
                episode_index=int(ep),
                frame_index=t,
                masks=None if mask is None else np.ascontiguousarray(mask),
                class_maps=classes,
                object_masks=objects,
                object_words=words,
            )
        )
    return out
