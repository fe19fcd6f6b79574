"""Synthetic LeRobot datasets (v2.1 or v3.0, h264 or AV1 via PyAV) for tests and the data benchmark.

Frames are smooth images whose brightness encodes (episode, frame), so a decoded frame identifies itself;
state and action values encode (episode, frame, dim) exactly.
"""

from __future__ import annotations

import json
import os

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

FPS = 10
H, W = 32, 48
MODALITY = {
    "state": {"arm": {"start": 0, "end": 3}, "hand": {"start": 3, "end": 5}},
    "action": {"arm": {"start": 0, "end": 3}, "hand": {"start": 3, "end": 4}},
    "video": {"front": {"original_key": "observation.images.front"}},
    "annotation": {"human.task_description": {"original_key": "annotation.human.task_description"}},
}
TASKS = ["pick the red cube", "open the drawer"]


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


def _features(codec: str, state_dim: int, action_dim: int, h: int, w: int) -> dict:
    vid = {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channel"]}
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
) -> str:
    """Write a LeRobot dataset (v2.1: one parquet/mp4 per episode; v3.0: all episodes packed in one file)."""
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
        "features": _features(codec, state_dim, action_dim, *size),
    }
    if v3:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    else:
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        info["total_videos"] = len(lengths)
        info["total_chunks"] = 1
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
        entry = {"episode_index": ep, "tasks": [TASKS[ep % 2]], "length": n}
        if v3:
            tables.append(table)
            frames += imgs
            entry.update(
                {
                    "data/chunk_index": 0,
                    "data/file_index": 0,
                    "dataset_from_index": start,
                    "dataset_to_index": start + n,
                    f"videos/{key}/chunk_index": 0,
                    f"videos/{key}/file_index": 0,
                    f"videos/{key}/from_timestamp": t0,
                    f"videos/{key}/to_timestamp": t0 + n / FPS,
                }
            )
        else:
            os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
            pq.write_table(table, f"{root}/data/chunk-000/episode_{ep:06d}.parquet")
            write_video(f"{root}/videos/chunk-000/{key}/episode_{ep:06d}.mp4", imgs, codec)
        episodes.append(entry)
        start += n
        t0 += n / FPS
    if v3:
        os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
        pq.write_table(pa.concat_tables(tables), f"{root}/data/chunk-000/file-000.parquet")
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
