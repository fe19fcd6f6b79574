"""Typed data configuration: the sources of a mixture, the window shape, normalisation and loader options.

``DataConfig.from_any`` accepts a ``DataConfig``, a plain dict or an ``ml_collections.ConfigDict`` (the
``config.data`` block of a training config), so the training configs stay ml_collections files.
Unknown keys fail with a ``ConfigError`` naming the field.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

from agra_jax.config.errors import ConfigError

FORMATS = ("lerobot", "rlds", "egodex")
NORM_MODES = ("minmax", "q99", "mean_std", "identity")
RESIZE_MODES = ("stretch", "crop", "pad")


class DataError(RuntimeError):
    """Bad input data; the message names the file and the episode."""


@dataclasses.dataclass(frozen=True)
class SourceConfig:
    """One dataset of a mixture.

    ``format``: ``lerobot`` (v2.x and v3.0, optional GR00T ``meta/modality.json``), ``rlds`` (a tfds
    dataset directory or a registered name with ``data_dir``) or ``egodex`` (``<task>/<k>.hdf5 + .mp4``).
    ``video_key``: LeRobot feature (``observation.images.cam``) or modality key (``video.cam``); RLDS
    observation key (``image``). ``state_keys``/``action_keys``: modality.json sub-keys (``left_arm``) or
    column names (LeRobot), ``/``-paths into the step (RLDS); concatenated in the given order; empty means the
    whole ``observation.state``/``action`` (LeRobot) or ``observation/state``/``action`` (RLDS).
    ``language_key``: LeRobot column indexing ``tasks`` (``task_index`` or a GR00T ``annotation.*`` column),
    RLDS step key. ``episodes``: optional subset of the dataset's episode indices.
    """

    name: str
    format: str
    path: str
    weight: float = 1.0
    embodiment_id: int = -1  # -1: the source's position in the mixture
    video_key: str = ""
    state_keys: tuple[str, ...] = ()
    action_keys: tuple[str, ...] = ()
    language_key: str = ""
    split: str = "train"  # RLDS split
    data_dir: str = ""  # RLDS: data_dir of a registered tfds name
    episodes: tuple[int, ...] = ()
    norm: tuple[tuple[str, str], ...] = ()  # per-source overrides of DataConfig.norm


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Windows, normalisation and loader settings shared by every source.

    A sample at frame ``t`` holds frames ``t + stride*j`` (``j < num_frames``), actions ``t .. t+K-1``,
    the state at ``t`` and the instruction at ``t``. ``norm`` maps ``state``/``action`` or a sub-key
    (``action.left_hand``, a modality.json key) to a mode in ``NORM_MODES``; sub-keys override the whole key.
    ``stats_path``: JSON written by ``python -m agra_jax.data.stats``; required unless every mode is identity.
    ``max_state_dim``/``max_action_dim``: 0 means the largest over the sources.
    """

    sources: tuple[SourceConfig, ...]
    num_frames: int = 17
    frame_stride: int = 1
    action_horizon: int = 16
    image_size: tuple[int, int] = (192, 336)  # (H, W) of the model
    resize_mode: str = "stretch"
    max_state_dim: int = 0
    max_action_dim: int = 0
    norm: tuple[tuple[str, str], ...] = (("state", "minmax"), ("action", "q99"))
    stats_path: str = ""
    skip_bad_episodes: bool = False
    check_videos: bool = True  # with skip_bad_episodes: open every video and check its frame count
    augment: bool = False
    crop_scale: float = 0.9  # augment: random crop keeps this fraction of each side (>= scale)
    color_jitter: float = 0.1  # augment: brightness/contrast/saturation factors in [1-j, 1+j]
    num_workers: int = 0  # grain mp_prefetch workers (0: decode in the main process)
    read_threads: int = 4
    prefetch: int = 16

    def validate(self) -> DataConfig:
        def fail(field: str, why: str):
            raise ConfigError(f"data.{field}: {why}")

        if not self.sources:
            raise ConfigError(
                "data.sources is empty: give at least one dataset, e.g. "
                '--config.data.sources=\'[{"name": "robot", "format": "lerobot", "path": "/data/robot"}]\''
            )
        names = [s.name for s in self.sources]
        if len(set(names)) != len(names):
            fail("sources", f"source names must be unique, got {names}")
        for i, s in enumerate(self.sources):
            if s.format not in FORMATS:
                fail(f"sources[{i}].format", f"{s.format!r} not in {FORMATS}")
            if not s.path:
                fail(f"sources[{i}].path", "empty")
            if not s.weight > 0:
                fail(f"sources[{i}].weight", f"must be > 0, got {s.weight}")
            for key, mode in s.norm:
                if mode not in NORM_MODES:
                    fail(f"sources[{i}].norm[{key}]", f"{mode!r} not in {NORM_MODES}")
        by_id: dict[int, int] = {}  # one embodiment id, one normalisation: the policy's assets are keyed by the id
        for i, s in enumerate(self.sources):
            j = by_id.setdefault(self.embodiment_id(i), i)
            if j != i:
                fail(
                    f"sources[{i}].embodiment_id",
                    f"sources {self.sources[j].name!r} and {s.name!r} share embodiment_id {self.embodiment_id(i)} "
                    "(-1 means the source's position); give each source its own id",
                )
        if self.num_frames < 1:
            fail("num_frames", f"must be >= 1, got {self.num_frames}")
        if self.frame_stride < 1:
            fail("frame_stride", f"must be >= 1, got {self.frame_stride}")
        if self.action_horizon < 1:
            fail("action_horizon", f"must be >= 1, got {self.action_horizon}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            fail("image_size", f"must be (H, W) > 0, got {self.image_size}")
        if self.resize_mode not in RESIZE_MODES:
            fail("resize_mode", f"{self.resize_mode!r} not in {RESIZE_MODES}")
        for key, mode in self.norm:
            if mode not in NORM_MODES:
                fail(f"norm[{key}]", f"{mode!r} not in {NORM_MODES}")
            if key.split(".")[0] not in ("state", "action"):
                fail(f"norm[{key}]", "keys are 'state', 'action' or 'state.<sub>'/'action.<sub>'")
        if not 0 < self.crop_scale <= 1:
            fail("crop_scale", f"must be in (0, 1], got {self.crop_scale}")
        if self.num_workers < 0:
            fail("num_workers", f"must be >= 0, got {self.num_workers}")
        return self

    def embodiment_id(self, i: int) -> int:
        s = self.sources[i]
        return i if s.embodiment_id < 0 else s.embodiment_id

    def norm_modes(self, i: int) -> dict[str, str]:
        """Resolved ``{key: mode}`` of source ``i`` (global modes, then its overrides)."""
        return {**dict(self.norm), **dict(self.sources[i].norm)}

    @staticmethod
    def from_any(cfg: Any) -> DataConfig:
        if isinstance(cfg, DataConfig):
            return cfg.validate()
        d = _plain(cfg)
        d = dict(d.get("data", d)) if "sources" not in d else d
        return DataConfig(**_fields(DataConfig, d, "DataConfig")).validate()


def _plain(x: Any) -> Any:
    if hasattr(x, "to_dict"):
        x = x.to_dict()
    if isinstance(x, Mapping):
        return {k: _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    return x


def _pairs(v: Any) -> tuple[tuple[str, str], ...]:
    return tuple(sorted(v.items())) if isinstance(v, Mapping) else tuple(tuple(p) for p in v)


def _fields(cls: type, d: Mapping[str, Any], where: str) -> dict[str, Any]:
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {unknown}; known: {sorted(known)}")
    out = dict(d)
    for key in ("norm",):
        if key in out:
            out[key] = _pairs(out[key])
    for key in ("state_keys", "action_keys", "episodes", "image_size"):
        if key in out:
            out[key] = tuple(out[key])
    if "sources" in out:
        srcs = out["sources"]
        srcs = list(srcs.values()) if isinstance(srcs, Mapping) else list(srcs)
        out["sources"] = tuple(
            s if isinstance(s, SourceConfig) else SourceConfig(**_fields(SourceConfig, s, f"{where}.sources[{i}]"))
            for i, s in enumerate(srcs)
        )
    return out
