"""Resizing frames to the model's image size: ``stretch``, ``crop`` or ``pad`` (``data.resize_mode``), the one
resize of the loader, the policy, evaluation and the diagnostics (no video decoding: ``agra_jax.data.video``)."""

from __future__ import annotations

import numpy as np


def resize(frames: np.ndarray, size: tuple[int, int], mode: str = "stretch") -> np.ndarray:
    """Resize uint8 ``[T, h, w, 3]`` to ``[T, H, W, 3]`` (bilinear, PIL).

    ``stretch``: ignore the aspect ratio; ``crop``: centre-crop to the target aspect, then resize;
    ``pad``: resize to fit inside, then pad with black (letterbox).
    """
    from PIL import Image  # not on the GPU image (no PIL): imported where frames are resized

    H, W = size
    T, h, w, _ = frames.shape
    if (h, w) == (H, W):
        return frames
    if mode == "crop":
        if w * H > W * h:  # too wide
            cw = max(1, round(h * W / H))
            x0 = (w - cw) // 2
            frames = frames[:, :, x0 : x0 + cw]
        else:
            ch = max(1, round(w * H / W))
            y0 = (h - ch) // 2
            frames = frames[:, y0 : y0 + ch]
        mode = "stretch"
    if mode == "stretch":
        return np.stack([np.asarray(Image.fromarray(f).resize((W, H), Image.BILINEAR)) for f in frames])
    scale = min(H / h, W / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    out = np.zeros((T, H, W, 3), np.uint8)
    y0, x0 = (H - nh) // 2, (W - nw) // 2
    for i, f in enumerate(frames):
        out[i, y0 : y0 + nh, x0 : x0 + nw] = np.asarray(Image.fromarray(f).resize((nw, nh), Image.BILINEAR))
    return out
