"""Synthetic LeRobot datasets (v2.1 or v3.0, h264 or AV1 via PyAV, or image-stored) for tests and the data benchmark.

Frames are smooth images whose brightness encodes (episode, frame), so a decoded frame identifies itself;
state and action values encode (episode, frame, dim) exactly. Image-stored sets (lerobot's ``use_videos=False``)
hold each frame in the parquet as the HF ``Image()`` struct ``{bytes, path}``: PNG or JPEG bytes embedded, or
only a path relative to the root (lerobot's ``images/`` layout, PNG files).
"""

from __future__ import annotations

import io
import json
import os

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

FPS = 10
H, W = 32, 48
MODALITY = {
    "state": {"arm": {"start": 0, "end": 3}, "hand": {"start": 3, "end": 5}},
    "action": {"arm": {"start": 0, "end": 3}, "hand": {"start": 3, "end": 4}},
    "video": {"front": {"original_key": "observation.images.front"}},
    "annotation": {"human.task_description": {"original_key": "annotation.human.task_description"}},
}
TASKS = ["pick the red cube", "open the drawer"]
IMAGE_FORMS = ("png", "jpeg", "path")  # write_lerobot(images=...): embedded PNG / JPEG bytes, or path-only PNG files
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # HF datasets' Image() in parquet
# lerobot's DEFAULT_IMAGE_PATH (v2.1: underscores; v3.0: hyphens), relative to the dataset root
IMAGE_PATH = {
    "v2": "images/{image_key}/episode_{episode_index:06d}/frame_{frame_index:06d}.png",
    "v3": "images/{image_key}/episode-{episode_index:06d}/frame-{frame_index:06d}.png",
}


def frame_image(ep: int, t: int, h: int = H, w: int = W) -> np.ndarray:
    """A smooth RGB frame: channel 0 encodes the frame index, channel 1 the episode, channel 2 a ramp."""
    img = np.empty((h, w, 3), np.uint8)
    img[..., 0] = (20 + 9 * t) % 256
    img[..., 1] = 40 + 30 * ep
    img[..., 2] = np.linspace(60, 180, w, dtype=np.uint8)[None, :]
    return img


def state_of(ep: int, n: int, dim: int = 5) -> np.ndarray:
    return (ep * 100 + np.arange(n)[:, None] + 0.01 * np.arange(dim)[None, :]).astype(np.float32)


def action_of(ep: int, n: int, dim: int = 4) -> np.ndarray:
    return (-(ep * 100) - np.arange(n)[:, None] * 0.5 + 0.1 * np.arange(dim)[None, :]).astype(np.float32)


def write_video(path: str, frames: list[np.ndarray], codec: str, fps: int = FPS) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with av.open(path, "w") as out:
        stream = out.add_stream(codec, rate=fps)
        stream.width, stream.height = frames[0].shape[1], frames[0].shape[0]
        stream.pix_fmt = "yuv420p"
        stream.options = {"crf": "10", "g": "4"} if codec == "libx264" else {"crf": "10", "g": "4", "preset": "12"}
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)


def encode_image(img: np.ndarray, fmt: str) -> bytes:
    """PNG or JPEG (quality 90) bytes of an RGB frame, as lerobot's image writer saves them (Pillow)."""
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format=fmt.upper(), **({"quality": 90} if fmt == "jpeg" else {}))
    return buf.getvalue()


def image_column(root: str, version: str, ep: int, imgs: list[np.ndarray], form: str, key: str) -> pa.Array:
    """One episode's frames as the parquet ``{bytes, path}`` column; ``form="path"`` writes the PNG files."""
    rows = []
    for t, img in enumerate(imgs):
        rel = IMAGE_PATH[version[:2]].format(image_key=key, episode_index=ep, frame_index=t)
        if form == "path":
            os.makedirs(os.path.dirname(os.path.join(root, rel)), exist_ok=True)
            Image.fromarray(img).save(os.path.join(root, rel))
            rows.append({"bytes": None, "path": rel})
        else:  # embedded: datasets' embed_storage keeps the file name only
            rows.append({"bytes": encode_image(img, form), "path": os.path.basename(rel).replace(".png", f".{form}")})
    return pa.array(rows, type=IMAGE_STRUCT)


def _features(codec: str, state_dim: int, action_dim: int, h: int, w: int, images: str = "") -> dict:
    vid = {"dtype": "image" if images else "video", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
    if not images:
        vid["info"] = {
            "video.fps": FPS,
            "video.height": h,
            "video.width": w,
            "video.codec": codec,
            "video.pix_fmt": "yuv420p",
        }
    scalar = {"shape": [1], "names": None}
    return {
        "observation.images.front": vid,
        "observation.state": {"dtype": "float32", "shape": [state_dim], "names": None},
        "action": {"dtype": "float32", "shape": [action_dim], "names": None},
        "annotation.human.task_description": {"dtype": "int64", **scalar},
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
    }


def frame_table(ep: int, n: int, start_index: int, state_dim: int, action_dim: int, drop: str = "") -> pa.Table:
    cols = {
        "observation.state": pa.array(list(state_of(ep, n, state_dim)), type=pa.list_(pa.float32())),
        "action": pa.array(list(action_of(ep, n, action_dim)), type=pa.list_(pa.float32())),
        "annotation.human.task_description": pa.array([ep % 2] * n, pa.int64()),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / FPS),
        "frame_index": pa.array(np.arange(n, dtype=np.int64)),
        "episode_index": pa.array([ep] * n, pa.int64()),
        "index": pa.array(np.arange(start_index, start_index + n, dtype=np.int64)),
        "task_index": pa.array([ep % 2] * n, pa.int64()),
    }
    cols.pop(drop, None)
    return pa.table(cols)


def write_lerobot(
    root: str,
    lengths: list[int],
    *,
    version: str = "v2.1",
    codec: str = "libx264",
    state_dim: int = 5,
    action_dim: int = 4,
    modality: dict | None = MODALITY,
    size: tuple[int, int] = (H, W),
    images: str = "",
) -> str:
    """Write a LeRobot dataset (v2.1: one parquet/mp4 per episode; v3.0: all episodes packed in one file).

    ``images`` (one of :data:`IMAGE_FORMS`) stores the camera in the parquet instead of videos, as lerobot's
    ``use_videos=False`` does: no ``videos/``, ``video_path`` null, the feature's dtype ``"image"``."""
    if images and images not in IMAGE_FORMS:
        raise ValueError(f"images={images!r}: expected one of {IMAGE_FORMS} or ''")
    os.makedirs(f"{root}/meta", exist_ok=True)
    v3 = version.startswith("v3")
    info = {
        "codebase_version": version,
        "robot_type": "toy",
        "total_episodes": len(lengths),
        "total_frames": int(sum(lengths)),
        "total_tasks": len(TASKS),
        "chunks_size": 1000,
        "fps": FPS,
        "splits": {"train": f"0:{len(lengths)}"},
        "features": _features(codec, state_dim, action_dim, *size, images=images),
    }
    if v3:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    else:
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        info["total_videos"] = 0 if images else len(lengths)
        info["total_chunks"] = 1
    if images:
        info["video_path"] = None
    with open(f"{root}/meta/info.json", "w") as f:
        json.dump(info, f, indent=2)
    if modality is not None:
        with open(f"{root}/meta/modality.json", "w") as f:
            json.dump(modality, f, indent=2)
    key = "observation.images.front"
    tables, frames, episodes, start, t0 = [], [], [], 0, 0.0
    for ep, n in enumerate(lengths):
        table = frame_table(ep, n, start, state_dim, action_dim)
        imgs = [frame_image(ep, t, *size) for t in range(n)]
        if images:
            table = table.add_column(0, key, image_column(root, version, ep, imgs, images, key))
        entry = {"episode_index": ep, "tasks": [TASKS[ep % 2]], "length": n}
        if v3:
            tables.append(table)
            frames += imgs
            entry.update({"data/chunk_index": 0, "data/file_index": 0})
            entry.update({"dataset_from_index": start, "dataset_to_index": start + n})
            if not images:
                entry.update(
                    {
                        f"videos/{key}/chunk_index": 0,
                        f"videos/{key}/file_index": 0,
                        f"videos/{key}/from_timestamp": t0,
                        f"videos/{key}/to_timestamp": t0 + n / FPS,
                    }
                )
        else:
            os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
            pq.write_table(table, f"{root}/data/chunk-000/episode_{ep:06d}.parquet")
            if not images:
                write_video(f"{root}/videos/chunk-000/{key}/episode_{ep:06d}.mp4", imgs, codec)
        episodes.append(entry)
        start += n
        t0 += n / FPS
    if v3:
        os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
        # image columns in small row groups, as HF datasets writes them: episodes straddle row groups
        rows = 4 if images else None
        pq.write_table(pa.concat_tables(tables), f"{root}/data/chunk-000/file-000.parquet", row_group_size=rows)
        if not images:
            write_video(f"{root}/videos/{key}/chunk-000/file-000.mp4", frames, codec)
        os.makedirs(f"{root}/meta/episodes/chunk-000", exist_ok=True)
        pq.write_table(pa.Table.from_pylist(episodes), f"{root}/meta/episodes/chunk-000/file-000.parquet")
        pq.write_table(
            pa.table({"task": TASKS, "task_index": pa.array(range(len(TASKS)), pa.int64())}),
            f"{root}/meta/tasks.parquet",
        )
    else:
        with open(f"{root}/meta/episodes.jsonl", "w") as f:
            f.writelines(json.dumps(e) + "\n" for e in episodes)
        with open(f"{root}/meta/tasks.jsonl", "w") as f:
            f.writelines(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    return root
