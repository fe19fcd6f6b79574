"""AGRA alignment targets (DESIGN.md step 2): frozen-encoder patch features on the video token grid.

For a clip of ``T = 1 + c k`` pixel frames the causal video VAE (temporal compression ``c = 4``) makes
``1 + k`` latent frames: latent 0 covers pixel frame 0, latent ``j >= 1`` covers frames
``1 + c (j - 1) .. c j``. Each latent frame's semantic reference is its *first* pixel frame:
``0, 1, 5, 9, ..., 1 + c (k - 1)`` (``0, 1, 5, 9, 13`` for 17 frames). Those frames are preprocessed
(resize to the encoder input, normalise), encoded to patch tokens ``[h_p, w_p, D]`` (32 x 32 for /14 at 448),
and resized to the video DiT token grid ``(H / (8 * 2), W / (8 * 2))`` (12 x 21 for 192 x 336 video).

Grid resize: bilinear with ``align_corners=False`` (both grids span the whole image; sample positions
are pixel centres, as ``F.interpolate``'s default) and ``antialias=True`` by default: the 32 -> 12 / 21
resize is a 2.7x / 1.5x downsample, and the antialiased triangle filter averages every patch an output
token covers, where plain bilinear reads only its two nearest patches per axis. The kernel is torch's
``F.interpolate(mode="bilinear", antialias=...)`` exactly (see :mod:`agra_jax.models.vit_resize`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models.target_encoders import VisionTransformer, preprocess
from agra_jax.models.vit_resize import resize_2d


def latent_frame_indices(num_frames: int, temporal_compression: int = 4) -> np.ndarray:
    """First pixel frame of each latent frame: ``[0, 1, 1 + c, ..., 1 + c (k - 1)]`` for ``1 + c k`` frames."""
    c = temporal_compression
    if c < 1:
        raise ValueError(f"temporal_compression must be >= 1, got {c}")
    if num_frames < 1 or (num_frames - 1) % c:
        raise ValueError(
            f"video has {num_frames} frames; the causal VAE needs 1 + {c}k frames "
            f"(e.g. {1 + c * max(1, num_frames // c)})"
        )
    return np.asarray([0] + [1 + c * j for j in range((num_frames - 1) // c)], np.int32)


def video_token_grid(height: int, width: int, spatial_compression: int = 8, patch_size: int = 2) -> tuple[int, int]:
    """Video DiT token grid of ``height x width`` frames: ``(H / (s p), W / (s p))`` (192x336 -> 12x21)."""
    f = spatial_compression * patch_size
    if height % f or width % f or height <= 0 or width <= 0:
        raise ValueError(
            f"video frames {height}x{width} must be multiples of spatial_compression*patch_size = "
            f"{spatial_compression}*{patch_size} = {f}"
        )
    return height // f, width // f


def resize_token_grid(tokens: jax.Array, out_hw: tuple[int, int], antialias: bool = True) -> jax.Array:
    """``[..., h, w, D]`` -> ``[..., H, W, D]`` float32 with torch's bilinear (``align_corners=False``)."""
    if tuple(tokens.shape[-3:-1]) == tuple(out_hw):
        return tokens.astype(jnp.float32)
    return resize_2d(tokens, out_hw, method="linear", antialias=antialias)


def build_agra_targets(
    encoder: VisionTransformer,
    variables: dict,
    video: jax.Array,
    *,
    token_grid: tuple[int, int] | None = None,
    temporal_compression: int = 4,
    spatial_compression: int = 8,
    patch_size: int = 2,
    antialias: bool = True,
) -> jax.Array:
    """uint8 video ``[B, T, H, W, 3]`` -> ``stop_gradient`` targets ``[B, 1 + (T - 1) / c, h, w, D]`` float32.

    ``token_grid`` defaults to :func:`video_token_grid` of the frames; pass it when the video DiT grid
    is known otherwise (it is then only checked for being positive).
    """
    if video.ndim != 5 or video.shape[-1] != 3:
        raise ValueError(f"video must be [B, T, H, W, 3] RGB, got shape {video.shape}")
    if video.dtype != jnp.uint8:
        raise ValueError(f"video must be uint8 pixels (0..255), got dtype {video.dtype}")
    b, t, h, w, _ = video.shape
    index = latent_frame_indices(t, temporal_compression)
    grid = video_token_grid(h, w, spatial_compression, patch_size) if token_grid is None else tuple(token_grid)
    if len(grid) != 2 or min(grid) <= 0:
        raise ValueError(f"token_grid must be two positive ints, got {token_grid}")
    frames = jnp.take(video, jnp.asarray(index), axis=1).reshape(b * len(index), h, w, 3)
    tokens = encoder.apply(variables, preprocess(frames, encoder.cfg))
    targets = resize_token_grid(tokens, grid, antialias=antialias)
    return jax.lax.stop_gradient(targets.reshape(b, len(index), *grid, targets.shape[-1]))
