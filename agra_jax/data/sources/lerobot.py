"""LeRobot v2.0/v2.1 and v3.0 datasets (pyarrow + PyAV; no torch, no lerobot), with GR00T's meta/modality.json.

v2.x: ``data/chunk-XXX/episode_XXXXXX.parquet`` per episode, ``videos/chunk-XXX/<key>/episode_XXXXXX.mp4``,
``meta/episodes.jsonl`` + ``meta/tasks.jsonl``. v3.0: packed ``data/chunk-XXX/file-YYY.parquet`` and
``videos/<key>/chunk-XXX/file-YYY.mp4``, ``meta/episodes/**.parquet`` (data file, ``videos/<key>/from_timestamp``)
and ``meta/tasks.parquet``. Paths come from ``info.json``'s ``data_path``/``video_path`` templates.
Frames are found by timestamp (``timestamp`` column, plus the episode's ``from_timestamp`` in v3). Image-stored
sets (``use_videos=False``: the camera feature's dtype ``"image"``, no ``videos/``) hold frame ``t`` in row ``t`` of
the episode's parquet rows, decoded by :mod:`agra_jax.data.images`.

GR00T: ``modality.json`` maps ``state.<k>``/``action.<k>`` to ``[start, end)`` slices of the concatenated
``observation.state``/``action`` (``original_key`` may name another column), ``video.<k>`` to an
``original_key`` feature, and ``annotation.<..>`` to integer columns indexing the tasks table.
"""

from __future__ import annotations

import glob
import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.images import decode_image, episode_rows, read_cells
from agra_jax.data.sources.base import LowDim, Source, check_array
from agra_jax.data.video import decode_at


def _read_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError as err:
        raise DataError(f"missing LeRobot metadata file {path}") from err
    except json.JSONDecodeError as err:
        raise DataError(f"invalid JSON in {path}: {err}") from err


def _read_jsonl(path: str) -> list[dict]:
    if not os.path.exists(path):
        raise DataError(f"missing LeRobot metadata file {path}")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def _column_2d(table: pa.Table, name: str) -> np.ndarray:
    col = table.column(name).combine_chunks()
    if pa.types.is_list(col.type) or pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1) if len(col) else flat.reshape(0, 0)
    return col.to_numpy(zero_copy_only=False).reshape(len(col), 1)


class LeRobotSource(Source):
    """A LeRobot v2.x / v3.0 dataset directory as a random-access episode source."""

    def __init__(self, cfg: SourceConfig):
        self.name, self.root = cfg.name, cfg.path
        meta = os.path.join(self.root, "meta")
        self.info = _read_json(os.path.join(meta, "info.json"))
        self.version = str(self.info.get("codebase_version", "v2.1"))
        self.v3 = self.version.startswith("v3")
        for field in ("fps", "features", "data_path"):
            if field not in self.info:
                raise DataError(f"{meta}/info.json: missing field {field!r}")
        self.fps = float(self.info["fps"])
        self.features = self.info["features"]
        mod_path = os.path.join(meta, "modality.json")
        self.modality = _read_json(mod_path) if os.path.exists(mod_path) else None
        self._where_meta = f"{meta}/info.json" + (" / modality.json" if self.modality else "")
        self.video_key = self._resolve_video_key(cfg.video_key)
        self.image_stored = self.features[self.video_key]["dtype"] == "image"
        self.state_spec = self._spec("state", "observation.state", cfg.state_keys)
        self.action_spec = self._spec("action", "action", cfg.action_keys)
        self.state_dim = sum(e - s for _, s, e, _ in self.state_spec)
        self.action_dim = sum(e - s for _, s, e, _ in self.action_spec)
        self.key_slices = {}
        for group, spec in (("state", self.state_spec), ("action", self.action_spec)):
            off = 0
            for _, s, e, key in spec:
                self.key_slices[f"{group}.{key}"] = (off, off + e - s)
                off += e - s
        self.language_key = self._resolve_language_key(cfg.language_key)
        self.tasks = self._read_tasks(meta)
        self._episodes = self._read_episodes(meta)
        if cfg.episodes:
            wanted = set(cfg.episodes)
            self._episodes = [ep for ep in self._episodes if ep["episode_index"] in wanted]
            missing = wanted - {ep["episode_index"] for ep in self._episodes}
            if missing:
                raise DataError(f"{self.root}: episodes {sorted(missing)} requested but not in the dataset")

    # ---- metadata -------------------------------------------------------------------------------------
    def _resolve_video_key(self, key: str) -> str:
        video_keys = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        if key.startswith("video.") and self.modality and key[6:] in self.modality.get("video", {}):
            key = self.modality["video"][key[6:]].get("original_key", f"observation.images.{key[6:]}")
        key = key or (video_keys[0] if video_keys else "")
        if key not in video_keys:
            raise DataError(f"{self._where_meta}: video key {key!r} is not a video or image feature; have {video_keys}")
        return key

    def _spec(self, group: str, default_col: str, keys: tuple[str, ...]) -> list[tuple[str, int, int, str]]:
        """``[(column, start, end, key)]`` concatenated in order."""
        table = (self.modality or {}).get(group, {})
        if not keys:
            keys = tuple(table) if table else (default_col,)
        spec = []
        for key in keys:
            if key in table:
                entry = table[key]
                col, start, end = entry.get("original_key", default_col), int(entry["start"]), int(entry["end"])
            elif key in self.features:
                col, start, end = key, 0, int(np.prod(self.features[key]["shape"]))
            else:
                raise DataError(f"{self._where_meta}: {group} key {key!r} is neither a modality.json key nor a feature")
            if col not in self.features:
                raise DataError(f"{self._where_meta}: {group}.{key} reads column {col!r}, absent from features")
            width = int(np.prod(self.features[col]["shape"]))
            if not 0 <= start < end <= width:
                raise DataError(
                    f"{self._where_meta}: {group}.{key} slice [{start}:{end}] disagrees with {col!r} of width {width}"
                )
            spec.append((col, start, end, key))
        return spec

    def _resolve_language_key(self, key: str) -> str:
        annotations = (self.modality or {}).get("annotation", {})
        if key.startswith("annotation.") and key[11:] in annotations:
            key = annotations[key[11:]].get("original_key", key)
        key = key or "task_index"
        if key not in self.features and key != "task_index":
            raise DataError(f"{self._where_meta}: language column {key!r} not in features")
        return key

    def _read_tasks(self, meta: str) -> dict[int, str]:
        if not self.v3:
            return {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(os.path.join(meta, "tasks.jsonl"))}
        path = os.path.join(meta, "tasks.parquet")
        if not os.path.exists(path):
            raise DataError(f"missing LeRobot metadata file {path}")
        t = pq.read_table(path)
        names = [n for n in t.column_names if n != "task_index" and pa.types.is_string(t.schema.field(n).type)]
        if "task_index" not in t.column_names or not names:
            raise DataError(f"{path}: expected a task string column and 'task_index', got {t.column_names}")
        return dict(zip(t.column("task_index").to_pylist(), t.column(names[0]).to_pylist(), strict=True))

    def _read_episodes(self, meta: str) -> list[dict]:
        if not self.v3:
            eps = _read_jsonl(os.path.join(meta, "episodes.jsonl"))
        else:
            files = sorted(glob.glob(os.path.join(meta, "episodes", "**", "*.parquet"), recursive=True))
            if not files:
                raise DataError(f"{meta}/episodes: no episode parquet files")
            cols = None
            eps = []
            for f in files:
                t = pq.read_table(f)
                cols = [c for c in t.column_names if not c.startswith("stats/")]
                eps += t.select(cols).to_pylist()
        for ep in eps:
            for field in ("episode_index", "length"):
                if field not in ep:
                    raise DataError(f"{meta}: an episode entry lacks {field!r}: {sorted(ep)[:8]}")
        return sorted(eps, key=lambda ep: ep["episode_index"])

    # ---- paths ----------------------------------------------------------------------------------------
    def _data_file(self, ep: dict) -> str:
        i = int(ep["episode_index"])
        if self.v3:
            rel = self.info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
        else:
            rel = self.info["data_path"].format(
                episode_chunk=i // int(self.info.get("chunks_size", 1000)), episode_index=i
            )
        return os.path.join(self.root, rel)

    def _video_file(self, ep: dict) -> str:
        i, k = int(ep["episode_index"]), self.video_key
        if self.v3:
            rel = self.info["video_path"].format(
                video_key=k, chunk_index=ep[f"videos/{k}/chunk_index"], file_index=ep[f"videos/{k}/file_index"]
            )
        else:
            chunk = i // int(self.info.get("chunks_size", 1000))
            rel = self.info["video_path"].format(episode_chunk=chunk, video_key=k, episode_index=i)
        return os.path.join(self.root, rel)

    # ---- Source ---------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def episode_index(self, pos: int) -> int:
        return int(self._episodes[pos]["episode_index"])

    def length(self, pos: int) -> int:
        return int(self._episodes[pos]["length"])

    def describe(self, pos: int) -> str:
        return f"{self.name} episode {self.episode_index(pos)} ({self._data_file(self._episodes[pos])})"

    def instructions(self) -> list[str]:
        return sorted(set(self.tasks.values()))

    def _read_low_dim(self, pos: int) -> LowDim:
        ep = self._episodes[pos]
        path, where = self._data_file(ep), self.describe(pos)
        cols = sorted({c for c, *_ in self.state_spec + self.action_spec} | {"timestamp", self.language_key})
        try:
            schema = pq.read_schema(path)
        except (OSError, pa.ArrowException) as err:
            raise DataError(f"{where}: cannot read parquet {path}: {err}") from err
        missing = [c for c in cols + (["episode_index"] if self.v3 else []) if c not in schema.names]
        if missing:
            raise DataError(f"{where}: parquet {path} lacks column(s) {missing}")
        filters = [("episode_index", "=", int(ep["episode_index"]))] if self.v3 else None
        try:
            table = pq.read_table(path, columns=cols, filters=filters)
        except (OSError, pa.ArrowException) as err:
            raise DataError(f"{where}: cannot read parquet {path}: {err}") from err
        arrays = {c: _column_2d(table, c) for c in cols}

        def gather(spec, group):
            parts = []
            for col, s, e, _key in spec:
                width = int(np.prod(self.features[col]["shape"]))
                arr = check_array(arrays[col], width, f"column {col!r}", where)
                parts.append(arr[:, s:e])
            return check_array(np.concatenate(parts, axis=1), sum(e - s for _, s, e, _ in spec), group, where)

        lang = arrays[self.language_key].reshape(-1).astype(np.int64)
        unknown = sorted(set(lang.tolist()) - set(self.tasks))
        if unknown:
            raise DataError(f"{where}: {self.language_key} values {unknown[:5]} not in the tasks table")
        instruction = np.array([self.tasks[int(i)] for i in lang], dtype=object)
        ts = arrays["timestamp"].reshape(-1).astype(np.float64)
        if self.v3 and not self.image_stored:
            ts = ts + float(ep[f"videos/{self.video_key}/from_timestamp"])
        return LowDim(gather(self.state_spec, "state"), gather(self.action_spec, "action"), instruction, ts)

    def frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        if self.image_stored:
            return self._image_frames(pos, np.asarray(frame_idx))
        ts = self.low_dim(pos).timestamps[np.asarray(frame_idx)]
        feature = self.features[self.video_key]
        video_fps = float((feature.get("info") or feature.get("video_info") or {}).get("video.fps", self.fps))
        return decode_at(self._video_file(self._episodes[pos]), ts, video_fps, where=f"{self.describe(pos)}: ")

    def _image_frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        """Rows ``frame_idx`` of the episode's image column, decoded (only their row groups are read)."""
        ep, key, where = self._episodes[pos], self.video_key, self.describe(pos)
        path = self._data_file(ep)
        try:
            pf = pq.ParquetFile(path)
            if key not in pf.schema_arrow.names:
                raise DataError(f"{where}: parquet {path} lacks image column {key!r}")
            rows = episode_rows(pf, int(ep["episode_index"]) if self.v3 else None)
            if len(rows) != self.length(pos) or frame_idx.min() < 0 or frame_idx.max() >= len(rows):
                raise DataError(
                    f"{where}: frames {frame_idx.tolist()} requested, parquet {path} holds {len(rows)} rows of the "
                    f"episode (metadata says {self.length(pos)})"
                )
            cells = read_cells(pf, key, rows[frame_idx])
        except (OSError, pa.ArrowException) as err:
            raise DataError(f"{where}: cannot read parquet {path}: {err}") from err
        frames = [
            decode_image(c, self.root, f"{where}: {key} frame {int(t)}") for c, t in zip(cells, frame_idx, strict=True)
        ]
        shapes = sorted({f.shape for f in frames})
        if len(shapes) > 1:
            raise DataError(f"{where}: {key} frames {frame_idx.tolist()} differ in shape: {shapes}")
        return np.stack(frames)
