"""Write scripted-expert demonstrations of the toy world as a LeRobot v2.1 dataset (GR00T flavour).

Layout under ``root``::

    meta/info.json  meta/episodes.jsonl  meta/tasks.jsonl  meta/episodes_stats.jsonl  meta/stats.json
    meta/modality.json                                  (GR00T: state/action slices, video, annotation)
    data/chunk-000/episode_000000.parquet               (one row per frame)
    videos/chunk-000/observation.images.top/episode_000000.mp4   (h264, yuv444p, crf 0 by default)
    toyworld/info.json                                  (world conventions, classes, palette, generator args)
    toyworld/episodes.jsonl                             (per episode: the full Scene to re-create it)
    toyworld/masks/episode_000000.npz                   (class_map, instance_map uint8 [T,H,W]; interaction bool)

An episode of ``T`` actions stores ``T + 1`` frames: frame ``t < T`` holds observation ``o_t`` and the expert
action ``a_t``; the last frame shows the outcome (object in the box) with the action "stay, gripper open"
``(0, 0, 0)``. ``next.reward`` is 1 once the task is solved, ``next.done`` marks the last frame. Only
successful demonstrations are written; failed episode seeds are listed in ``toyworld/info.json``.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from agra_jax.toyworld.env import DEFAULT_HORIZON, ToyWorldEnv
from agra_jax.toyworld.expert import expert_episode
from agra_jax.toyworld.render import TEXTURES
from agra_jax.toyworld.splits import sample_scene
from agra_jax.toyworld.world import (
    ACTION_HIGH,
    ACTION_LOW,
    ACTION_NAMES,
    CLASSES,
    COLORS,
    CONTAINER_COLORS,
    HAND_COLORS,
    INSTANCE_CONTAINER0,
    INSTANCE_OBJECT0,
    INSTANCE_ROBOT,
    MAX_STEP,
    STATE_NAMES,
    TABLE,
    WORLD_H,
    WORLD_W,
    Scene,
    WorldError,
)

CODEBASE_VERSION = "v2.1"
CAMERA = "top"
VIDEO_KEY = f"observation.images.{CAMERA}"
ANNOTATION_KEY = "annotation.human.action.task_description"
CHUNK_SIZE = 1000
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO_PATH = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
MASK_PATH = "toyworld/masks/episode_{episode_index:06d}.npz"
COLUMNS = (
    "observation.state",
    "action",
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
    ANNOTATION_KEY,
    "next.reward",
    "next.done",
)


def encode_video(path: Path, frames: np.ndarray, fps: int, crf: int = 0, pix_fmt: str = "yuv444p") -> None:
    """h264 via PyAV; frame ``i`` gets pts ``i`` in time base ``1/fps``. ``crf=0`` is lossless in YUV."""
    path.parent.mkdir(parents=True, exist_ok=True)
    import av  # PyAV only where videos are written: the toy world's readers (the benchmarks' targets) need none

    with av.open(str(path), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], pix_fmt
        stream.codec_context.time_base = Fraction(1, fps)
        stream.options = {"crf": str(crf), "g": "2", "preset": "medium"}
        for i, img in enumerate(frames):
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            frame.pts = i
            frame.time_base = Fraction(1, fps)
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))


def _vector_stats(x: np.ndarray, quantiles: bool = False) -> dict[str, list]:
    x = np.asarray(x, np.float64).reshape(len(x), -1)
    s = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0), "count": np.array([len(x)])}
    if quantiles:
        for q in (1, 10, 50, 90, 99):
            s[f"q{q:02d}"] = np.quantile(x, q / 100.0, axis=0)
    return {k: v.tolist() for k, v in s.items()}


def _image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel stats of ``frames / 255`` with LeRobot's ``[3, 1, 1]`` shape."""
    x = frames.reshape(-1, 3)
    mean = x.mean(0, dtype=np.float64)
    std = np.sqrt(np.maximum((x.astype(np.float32) ** 2).mean(0, dtype=np.float64) - mean**2, 0.0))
    s = {"min": x.min(0), "max": x.max(0), "mean": mean, "std": std}
    out = {k: (np.asarray(v, np.float64) / 255.0).reshape(3, 1, 1).tolist() for k, v in s.items()}
    return {**out, "count": [len(frames)]}


def _aggregate(stats: list[dict[str, list]]) -> dict[str, list]:
    """Pooled min/max/mean/std/count over episodes (the formula LeRobot's ``aggregate_stats`` uses)."""
    n = np.array([s["count"][0] for s in stats], np.float64)
    mean = [np.asarray(s["mean"]) for s in stats]
    std = [np.asarray(s["std"]) for s in stats]
    w = (n / n.sum()).reshape(-1, *([1] * mean[0].ndim))
    m = np.sum(w * np.stack(mean), axis=0)
    var = np.sum(w * (np.stack(std) ** 2 + (np.stack(mean) - m) ** 2), axis=0)
    return {
        "min": np.min(np.stack([np.asarray(s["min"]) for s in stats]), axis=0).tolist(),
        "max": np.max(np.stack([np.asarray(s["max"]) for s in stats]), axis=0).tolist(),
        "mean": m.tolist(),
        "std": np.sqrt(var).tolist(),
        "count": [int(n.sum())],
    }


def _features(height: int, width: int, fps: int, pix_fmt: str) -> dict[str, Any]:
    scalar = {"shape": [1], "names": None}
    return {
        "observation.state": {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)},
        "action": {"dtype": "float32", "shape": [len(ACTION_NAMES)], "names": list(ACTION_NAMES)},
        VIDEO_KEY: {
            "dtype": "video",
            "shape": [height, width, 3],
            "names": ["height", "width", "channels"],
            "info": {
                "video.height": height,
                "video.width": width,
                "video.codec": "h264",
                "video.pix_fmt": pix_fmt,
                "video.is_depth_map": False,
                "video.fps": fps,
                "video.channels": 3,
                "has_audio": False,
            },
        },
        "timestamp": {"dtype": "float32", **scalar},
        "frame_index": {"dtype": "int64", **scalar},
        "episode_index": {"dtype": "int64", **scalar},
        "index": {"dtype": "int64", **scalar},
        "task_index": {"dtype": "int64", **scalar},
        ANNOTATION_KEY: {"dtype": "int64", **scalar},
        "next.reward": {"dtype": "float32", **scalar},
        "next.done": {"dtype": "bool", **scalar},
    }


MODALITY = {
    "state": {"hand_xy": {"start": 0, "end": 2}, "grip": {"start": 2, "end": 3}, "held": {"start": 3, "end": 4}},
    "action": {"hand_dxy": {"start": 0, "end": 2, "absolute": False}, "grip": {"start": 2, "end": 3, "absolute": True}},
    "video": {CAMERA: {"original_key": VIDEO_KEY}},
    "annotation": {"human.action.task_description": {}},
}


def _table(state, action, ep: int, start: int, task: int, fps: int, success: np.ndarray) -> pa.Table:
    n = len(state)
    fixed = lambda a, d: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1), pa.float32()), d)
    cols = {
        "observation.state": fixed(state, state.shape[1]),
        "action": fixed(action, action.shape[1]),
        "timestamp": pa.array(np.arange(n, dtype=np.float32) / np.float32(fps), pa.float32()),
        "frame_index": pa.array(np.arange(n), pa.int64()),
        "episode_index": pa.array(np.full(n, ep), pa.int64()),
        "index": pa.array(start + np.arange(n), pa.int64()),
        "task_index": pa.array(np.full(n, task), pa.int64()),
        ANNOTATION_KEY: pa.array(np.full(n, task), pa.int64()),
        "next.reward": pa.array(success.astype(np.float32), pa.float32()),
        "next.done": pa.array(np.arange(n) == n - 1, pa.bool_()),
    }
    return pa.table([cols[c] for c in COLUMNS], names=list(COLUMNS))


def _jsonl(path: Path, rows: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def write_dataset(
    out: str | Path,
    episodes: int,
    split: str = "id",
    seed: int = 0,
    height: int = 64,
    width: int = 96,
    fps: int = 10,
    horizon: int = DEFAULT_HORIZON,
    expert_noise: float = 0.1,
    crf: int = 0,
    pix_fmt: str = "yuv444p",
    overwrite: bool = False,
    on_episode: Callable[[int], None] | None = None,
) -> dict[str, Any]:
    """Generate ``episodes`` successful expert demonstrations of ``split`` into ``out``; returns a summary.
    ``on_episode(n)`` is called after each written episode with the number written so far (progress lines)."""
    root = Path(out)
    if episodes < 1:
        raise WorldError(f"episodes: need >= 1, got {episodes}")
    env = ToyWorldEnv(split, seed, height, width, horizon)  # validates sizes and horizon before touching disk
    sample_scene(split, seed, 0)  # validates split and seed
    if root.exists() and any(root.iterdir()):
        if not overwrite:
            raise WorldError(f"out: {root} exists and is not empty (pass overwrite=True / --overwrite)")
        shutil.rmtree(root)
    for d in ("meta", "toyworld/masks"):
        (root / d).mkdir(parents=True, exist_ok=True)
    tasks: dict[str, int] = {}
    ep_rows, stat_rows, scene_rows, skipped, lengths, all_states, all_actions = [], [], [], [], [], [], []
    total, ep_seed, t0 = 0, 0, time.perf_counter()
    while len(ep_rows) < episodes:
        if ep_seed >= 2 * episodes + 100:
            raise WorldError(f"{split}: the expert failed on {len(skipped)} of {ep_seed} episode seeds")
        observations, taken, infos = expert_episode(env, ep_seed, expert_noise, seed)
        if not infos[-1]["success"]:
            skipped.append(ep_seed)
            ep_seed += 1
            continue
        # One row per observation; the final one gets a zero action and repeats the last step's reward.
        rewards = [float(i["success"]) for i in infos] + [float(infos[-1]["success"])]
        masks = [(o["class_map"], o["instance_map"], o["mask"]) for o in observations]
        ep, scene, n = len(ep_rows), env.scene, len(observations)
        task = tasks.setdefault(scene.instruction, len(tasks))
        state, frames = np.stack([o["state"] for o in observations]), np.stack([o["image"] for o in observations])
        action = np.concatenate([taken, np.zeros((1, 3), np.float32)])
        chunk = ep // CHUNK_SIZE
        data_file = root / DATA_PATH.format(episode_chunk=chunk, episode_index=ep)
        data_file.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_table(state, action, ep, total, task, fps, np.asarray(rewards) > 0), data_file)
        video = root / VIDEO_PATH.format(episode_chunk=chunk, video_key=VIDEO_KEY, episode_index=ep)
        encode_video(video, frames, fps, crf, pix_fmt)
        cls, inst, inter = (np.stack(m) for m in zip(*masks, strict=True))
        np.savez_compressed(
            root / MASK_PATH.format(episode_index=ep), class_map=cls, instance_map=inst, interaction=inter
        )
        idx = np.arange(n)
        stats = {
            "observation.state": _vector_stats(state),
            "action": _vector_stats(action),
            VIDEO_KEY: _image_stats(frames),
            "timestamp": _vector_stats(idx / fps),
            "frame_index": _vector_stats(idx),
            "episode_index": _vector_stats(np.full(n, ep)),
            "index": _vector_stats(total + idx),
            "task_index": _vector_stats(np.full(n, task)),
        }
        ep_rows.append({"episode_index": ep, "tasks": [scene.instruction], "length": n})
        if on_episode is not None:
            on_episode(len(ep_rows))
        stat_rows.append({"episode_index": ep, "stats": stats})
        scene_rows.append({"episode_index": ep, "episode_seed": ep_seed, "length": n, "scene": scene.to_dict()})
        lengths.append(n - 1)
        all_states.append(state)
        all_actions.append(action)
        total += n
        ep_seed += 1
    elapsed = time.perf_counter() - t0
    n_chunks = (episodes - 1) // CHUNK_SIZE + 1
    info_json = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": "toyworld_gripper",
        "total_episodes": episodes,
        "total_frames": total,
        "total_tasks": len(tasks),
        "total_videos": episodes,
        "total_chunks": n_chunks,
        "chunks_size": CHUNK_SIZE,
        "fps": fps,
        "splits": {"train": f"0:{episodes}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH,
        "features": _features(height, width, fps, pix_fmt),
    }
    (root / "meta/info.json").write_text(json.dumps(info_json, indent=2))
    (root / "meta/modality.json").write_text(json.dumps(MODALITY, indent=2))
    _jsonl(root / "meta/episodes.jsonl", ep_rows)
    _jsonl(root / "meta/tasks.jsonl", [{"task_index": i, "task": t} for t, i in tasks.items()])
    _jsonl(root / "meta/episodes_stats.jsonl", stat_rows)
    glob = {k: _aggregate([r["stats"][k] for r in stat_rows]) for k in stat_rows[0]["stats"]}
    for k, x in (("observation.state", all_states), ("action", all_actions)):  # quantiles, from all frames
        q = _vector_stats(np.concatenate(x), quantiles=True)
        glob[k].update({name: v for name, v in q.items() if name.startswith("q")})
    (root / "meta/stats.json").write_text(json.dumps(glob, indent=2))
    _jsonl(root / "toyworld/episodes.jsonl", scene_rows)
    summary = {
        "split": split,
        "seed": seed,
        "episodes": episodes,
        "frames": total,
        "tasks": len(tasks),
        "skipped_episode_seeds": skipped,
        "actions_per_episode": {"min": min(lengths), "mean": float(np.mean(lengths)), "max": max(lengths)},
        "seconds_per_episode": elapsed / episodes,
    }
    world = {
        "world_size_wh": [WORLD_W, WORLD_H],
        "table_xyxy": list(TABLE),
        "max_step": MAX_STEP,
        "state_names": list(STATE_NAMES),
        "action_names": list(ACTION_NAMES),
        "action_low": ACTION_LOW.tolist(),
        "action_high": ACTION_HIGH.tolist(),
        "classes": list(CLASSES),
        "instance_ids": {
            "background_table": 0,
            "robot": INSTANCE_ROBOT,
            "container0": INSTANCE_CONTAINER0,
            "object0": INSTANCE_OBJECT0,
        },
        "palette": {"objects": COLORS, "containers": CONTAINER_COLORS, "hand": HAND_COLORS},
        "textures": sorted(TEXTURES),
        "mask_path": MASK_PATH,
        "mask_arrays": {"class_map": "uint8 [T,H,W]", "instance_map": "uint8 [T,H,W]", "interaction": "bool [T,H,W]"},
    }
    args = {
        "height": height,
        "width": width,
        "fps": fps,
        "horizon": horizon,
        "expert_noise": expert_noise,
        "crf": crf,
        "pix_fmt": pix_fmt,
    }
    (root / "toyworld/info.json").write_text(json.dumps({**summary, "args": args, "world": world}, indent=2))
    return summary


def read_ground_truth(root: str | Path, episode_index: int) -> dict[str, np.ndarray]:
    """The side file of an episode: ``class_map``, ``instance_map`` uint8 ``[T, H, W]``, ``interaction`` bool."""
    path = Path(root) / MASK_PATH.format(episode_index=episode_index)
    if not path.exists():
        raise WorldError(f"episode {episode_index}: missing ground-truth file {path}")
    with np.load(path) as z:
        return {k: z[k] for k in ("class_map", "instance_map", "interaction")}


def read_scenes(root: str | Path) -> dict[int, Scene]:
    """``{episode_index: Scene}`` of every episode of the dataset (one read of ``toyworld/episodes.jsonl``)."""
    path = Path(root) / "toyworld/episodes.jsonl"
    if not path.exists():
        raise WorldError(f"missing toy-world episode file {path}")
    rows = (json.loads(line) for line in path.read_text().splitlines() if line.strip())
    return {int(row["episode_index"]): Scene.from_dict(row["scene"]) for row in rows}


def read_scene(root: str | Path, episode_index: int) -> Scene:
    """The ``Scene`` that re-creates episode ``episode_index`` (``ToyWorldEnv.reset(scene=...)``)."""
    scenes = read_scenes(root)
    if episode_index not in scenes:
        raise WorldError(f"{Path(root) / 'toyworld/episodes.jsonl'}: no episode {episode_index}")
    return scenes[episode_index]
