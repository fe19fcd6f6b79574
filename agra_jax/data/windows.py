"""Training windows: which frames, actions and state one sample holds, episode-end padding, augmentation.

A window starts at every frame ``t`` of an episode of length ``N``:

- ``video``: frames ``min(t + stride*j, N-1)`` for ``j = 0..T-1`` (frame 0 is the current frame; past the
  episode end the last frame repeats), resized to ``image_size``;
- ``actions``: ``action[min(t + k, N-1)]`` for ``k = 0..K-1``; ``action_mask`` is 0 for ``t + k >= N``
  (the repeated last action is a pad, never a target) and on dims past the source's action width;
- ``state``: ``state[t]``; ``instruction``: the instruction in force at frame ``t``.

State and actions are normalised per source, then zero-padded to the mixture's max widths.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agra_jax.data.normalize import Normalizer
from agra_jax.data.resize import resize
from agra_jax.data.sources.base import Source


def window_index(source: Source, positions: list[int]) -> np.ndarray:
    """``[M, 2]`` int64 rows ``(episode position, start frame)`` over the given episodes."""
    rows = [np.stack([np.full(source.length(p), p), np.arange(source.length(p))], 1) for p in positions]
    return np.concatenate(rows).astype(np.int64) if rows else np.zeros((0, 2), np.int64)


@dataclasses.dataclass(frozen=True)
class WindowSpec:
    num_frames: int
    frame_stride: int
    action_horizon: int
    image_size: tuple[int, int]
    resize_mode: str
    max_state_dim: int
    max_action_dim: int


def make_window(
    source: Source,
    normalizer: Normalizer,
    spec: WindowSpec,
    pos: int,
    t: int,
    embodiment_id: int,
    instruction_ids: dict[str, int],
) -> dict[str, np.ndarray]:
    """One sample of the batch contract (see ``pipeline``), without the batch axis."""
    n = source.length(pos)
    low = source.low_dim(pos)
    clip = np.minimum(t + spec.frame_stride * np.arange(spec.num_frames), n - 1)
    uniq, inverse = np.unique(clip, return_inverse=True)
    video = resize(source.frames(pos, uniq), spec.image_size, spec.resize_mode)[inverse]
    steps = t + np.arange(spec.action_horizon)
    valid = (steps < n).astype(np.float32)
    actions = normalizer.normalize("action", low.action[np.minimum(steps, n - 1)])
    state = normalizer.normalize("state", low.state[t])
    da, ds = source.action_dim, source.state_dim
    out_actions = np.zeros((spec.action_horizon, spec.max_action_dim), np.float32)
    out_actions[:, :da] = actions
    mask = np.zeros_like(out_actions)
    mask[:, :da] = valid[:, None]
    out_state = np.zeros(spec.max_state_dim, np.float32)
    out_state[:ds] = state
    state_mask = np.zeros(spec.max_state_dim, np.float32)
    state_mask[:ds] = 1.0
    return {
        "video": np.ascontiguousarray(video, np.uint8),
        "state": out_state,
        "state_mask": state_mask,
        "actions": out_actions,
        "action_mask": mask,
        "embodiment_id": np.int32(embodiment_id),
        "instruction_id": np.int32(instruction_ids[low.instruction[t]]),
        "episode_index": np.int32(source.episode_index(pos)),
        "frame_index": np.int32(t),
    }


def augment(video: np.ndarray, rng: np.random.Generator, crop_scale: float, jitter: float) -> np.ndarray:
    """Same random crop (side fraction in [crop_scale, 1], resized back) and colour jitter for every frame."""
    T, H, W, _ = video.shape
    s = rng.uniform(crop_scale, 1.0)
    ch, cw = max(1, int(round(H * s))), max(1, int(round(W * s)))
    y0, x0 = rng.integers(0, H - ch + 1), rng.integers(0, W - cw + 1)
    out = resize(video[:, y0 : y0 + ch, x0 : x0 + cw], (H, W), "stretch").astype(np.float32)
    b, c, sat = rng.uniform(1 - jitter, 1 + jitter, size=3)
    out = out * b
    mean = out.mean(axis=(1, 2, 3), keepdims=True)
    out = (out - mean) * c + mean
    gray = out.mean(axis=-1, keepdims=True)
    out = (out - gray) * sat + gray
    return np.clip(np.round(out), 0, 255).astype(np.uint8)
