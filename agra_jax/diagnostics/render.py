"""Pictures for the diagnostics: heat colour map, overlays of token-grid maps on frames, labelled grids, mp4."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from agra_jax.toyworld.lerobot_writer import encode_video

# A perceptually ordered dark-blue -> red -> yellow -> white ramp (inferno-like), 6 anchors.
_ANCHORS = np.asarray(
    [[0, 0, 4], [40, 11, 84], [120, 28, 109], [200, 60, 70], [250, 150, 30], [252, 255, 164]], np.float64
)


def heat(x: np.ndarray) -> np.ndarray:
    """Map values in [0, 1] ``[...]`` to uint8 RGB ``[..., 3]``."""
    x = np.clip(np.asarray(x, np.float64), 0.0, 1.0) * (len(_ANCHORS) - 1)
    lo = np.floor(x).astype(int).clip(0, len(_ANCHORS) - 2)
    f = (x - lo)[..., None]
    return np.round(_ANCHORS[lo] * (1 - f) + _ANCHORS[lo + 1] * f).astype(np.uint8)


def upsample(grid_map: np.ndarray, size: tuple[int, int], smooth: bool = True) -> np.ndarray:
    """``[gh, gw]`` (or ``[gh, gw, 3]`` in [0, 1]) -> ``[H, W(, 3)]`` float, bilinear or nearest."""
    m = np.asarray(grid_map, np.float32)
    resample = Image.BILINEAR if smooth else Image.NEAREST
    if m.ndim == 2:
        return np.asarray(Image.fromarray(m, mode="F").resize((size[1], size[0]), resample), np.float32)
    return np.stack([upsample(m[..., c], size, smooth) for c in range(m.shape[-1])], axis=-1)


def overlay(frame: np.ndarray, grid_map: np.ndarray, alpha: float = 0.55, mask: np.ndarray | None = None) -> np.ndarray:
    """A min-max normalised token map, upsampled and alpha-blended over ``frame`` (uint8); the mask outline green."""
    m = np.asarray(grid_map, np.float64)
    span = m.max() - m.min()
    m = (m - m.min()) / span if span > 0 else np.zeros_like(m)
    hm = heat(upsample(m, frame.shape[:2]))
    out = (1 - alpha) * frame.astype(np.float64) + alpha * hm
    out = np.round(out).astype(np.uint8)
    if mask is not None:
        out[outline(mask)] = (0, 255, 0)
    return out


def outline(mask: np.ndarray) -> np.ndarray:
    """Boundary pixels of a bool mask ``[H, W]`` (4-neighbourhood)."""
    m = np.asarray(mask, bool)
    p = np.pad(m, 1)
    interior = p[:-2, 1:-1] & p[2:, 1:-1] & p[1:-1, :-2] & p[1:-1, 2:]
    return m & ~interior


def save_grid(path: str | Path, rows: list[list[np.ndarray]], col_titles: list[str], row_titles: list[str], scale=2):
    """uint8 RGB tiles (same size) in a labelled grid PNG; returns the path."""
    h, w = rows[0][0].shape[:2]
    pad, top, left = 2, 12, 0
    cell_h, cell_w = h * scale + pad, w * scale + pad
    canvas = Image.new("RGB", (left + len(rows[0]) * cell_w, top + len(rows) * (cell_h + top)), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for c, title in enumerate(col_titles):
        draw.text((left + c * cell_w + 2, 0), title, fill=(0, 0, 0))
    for r, row in enumerate(rows):
        y0 = top + r * (cell_h + top)
        draw.text((2, y0), row_titles[r], fill=(80, 80, 80))
        for c, tile in enumerate(row):
            img = Image.fromarray(np.ascontiguousarray(tile)).resize((w * scale, h * scale), Image.NEAREST)
            canvas.paste(img, (left + c * cell_w, y0 + top))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return path


def save_mp4(path: str | Path, frames: np.ndarray, fps: int = 4) -> Path:
    """uint8 ``[T, H, W, 3]`` -> h264 mp4 (lossless yuv444p, PyAV), each frame shown ``1 / fps`` s."""
    path = Path(path)
    frames = np.asarray(frames, np.uint8)
    h, w = frames.shape[1:3]
    frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)))  # libx264 wants even sizes
    encode_video(path, frames, fps)
    return path


def write_json(path: str, report: dict) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as fh:
        json.dump(report, fh, indent=2)
    return path
