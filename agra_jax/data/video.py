"""Video decoding with PyAV (bundled FFmpeg: h264, HEVC, AV1 via libdav1d): frames by timestamp (resizing:
``agra_jax.data.resize``).

Frames are selected by presentation time, as LeRobot does: the frame whose time is nearest to each
requested timestamp, within half a frame period. One seek (to the keyframe before the first request)
then a forward decode serves a whole clip. Containers are opened per call, inside the worker.
"""

from __future__ import annotations

import av
import numpy as np

from agra_jax.data.config import DataError


def video_info(path: str, where: str = "") -> tuple[int, float, int, int]:
    """``(num_frames, fps, height, width)`` of the first video stream, from the container header."""
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            frames = stream.frames
            fps = float(stream.average_rate or stream.guessed_rate or 0)
            if not frames and stream.duration and stream.time_base:
                frames = int(round(float(stream.duration * stream.time_base) * fps))
            return int(frames), fps, stream.codec_context.height, stream.codec_context.width
    except (av.FFmpegError, IndexError, OSError) as err:
        raise DataError(f"{where}cannot open video {path}: {err}") from err


def decode_at(path: str, timestamps: np.ndarray, fps: float, where: str = "") -> np.ndarray:
    """Decode the frames nearest to ``timestamps`` (seconds, any order) -> uint8 ``[T, H, W, 3]`` RGB.

    Raises ``DataError`` naming ``path`` (and ``where``, e.g. the episode) when the file is corrupt or a
    timestamp lies past the last decodable frame (a short video).
    """
    ts = np.asarray(timestamps, np.float64)
    order = np.argsort(ts, kind="stable")
    tol = 0.5 / fps + 1e-4
    out: list[np.ndarray | None] = [None] * len(ts)
    k = 0
    last_time = None
    try:
        with av.open(path) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            first = float(ts[order[0]])
            if first > 2 * tol:
                container.seek(int(max(first - tol, 0) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                t = float(frame.pts * stream.time_base) if frame.pts is not None else float(frame.time or 0.0)
                last_time = t
                rgb = None
                while k < len(order) and abs(t - ts[order[k]]) <= tol:
                    rgb = frame.to_ndarray(format="rgb24") if rgb is None else rgb
                    out[order[k]] = rgb
                    k += 1
                if k == len(order) or t > ts[order[k]] + tol:  # done, or the requested frame is absent
                    break
    except av.FFmpegError as err:
        raise DataError(f"{where}corrupt video {path}: {err}") from err
    if k < len(order):
        missing = float(ts[order[k]])
        raise DataError(
            f"{where}video {path} has no frame at t={missing:.4f}s (last decoded frame at "
            f"{'none' if last_time is None else f'{last_time:.4f}s'}): video shorter than the episode or corrupt"
        )
    return np.stack(out)
