"""RLDS (Open-X-Embodiment style) datasets through tensorflow-datasets.

``cfg.path`` is a tfds dataset directory (``<name>/<version>/`` with ``dataset_info.json``) or a registered
name (with ``cfg.data_dir``). An episode is ``{"steps": [...], "episode_metadata": ...}``; a step holds
``observation/<image key>`` (encoded image), optional ``observation/<state keys>``, ``action`` (a tensor or
a dict: name the leaves with ``action_keys``), ``language_instruction``.

On open, one pass over the split (images left encoded, ``tfds.decode.SkipDecoding``) collects every
episode's low-dim data (small) and lengths. Frames are decoded on demand: ``array_record`` datasets by
random access (``as_data_source``, no tf.data), ``tfrecord`` datasets (sequential format) by reading the
one-episode split slice ``split[i:i+1]``. Reading tfrecord needs the ``rlds`` extra (``tensorflow-cpu``).
"""

from __future__ import annotations

import io
import os

import numpy as np
from PIL import Image

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.sources.base import LowDim, Source, check_array


def _get(tree, path: str, where: str):
    node = tree
    for part in path.split("/"):
        if not isinstance(node, dict) or part not in node:
            have = sorted(node) if isinstance(node, dict) else type(node).__name__
            raise DataError(f"{where}: step has no {path!r} (at {part!r}; have {have})")
        node = node[part]
    return node


def _stack_steps(steps: list[dict]) -> dict:
    if isinstance(steps[0], dict):
        return {k: _stack_steps([s[k] for s in steps]) for k in steps[0]}
    return np.asarray(steps, dtype=object if isinstance(steps[0], str | bytes) else None)


def _text(x) -> str:
    x = x.numpy() if hasattr(x, "numpy") else x
    return x.decode() if isinstance(x, bytes) else str(x)


def _as_2d(x) -> np.ndarray:
    x = np.asarray(x.numpy() if hasattr(x, "numpy") else x, np.float64)
    return x.reshape(len(x), -1)


class RLDSSource(Source):
    """A tfds RLDS split as a random-access episode source."""

    def __init__(self, cfg: SourceConfig):
        self.name, self.path, self.data_dir, self.split = cfg.name, cfg.path, cfg.data_dir, cfg.split
        self.image_key = cfg.video_key or "image"
        self.state_paths = list(cfg.state_keys) or ["observation/state"]
        self.action_paths = list(cfg.action_keys) or ["action"]
        self.language_key = cfg.language_key or "language_instruction"
        builder = self._builder()
        self.file_format = str(getattr(builder.info.file_format, "value", builder.info.file_format))
        obs = builder.info.features["steps"]["observation"]
        if self.image_key not in obs:
            raise DataError(f"{self.where}: observation has no image {self.image_key!r}; have {sorted(obs.keys())}")
        fps = (builder.info.metadata or {}).get("fps") if builder.info.metadata else None
        self.fps = float(fps or 10.0)
        self._low, self._index = [], []
        if self.file_format == "array_record":
            episodes = builder.as_data_source(split=self.split, decoders=self._decoders())
        else:
            episodes = builder.as_dataset(split=self.split, decoders=self._decoders(), shuffle_files=False)
        for i, episode in enumerate(episodes):
            if cfg.episodes and i not in cfg.episodes:
                continue
            self._index.append(i)
            self._low.append(self._episode_low_dim(episode["steps"], i))
        if not self._low:
            raise DataError(f"{self.where}: split {self.split!r} has no episodes")
        self.state_dim = self._low[0].state.shape[1]
        self.action_dim = self._low[0].action.shape[1]
        self.key_slices = {}
        for group, paths in (("state", self.state_paths), ("action", self.action_paths)):
            off = 0
            for p, width in zip(paths, self._widths[group], strict=True):
                self.key_slices[f"{group}.{p.split('/')[-1]}"] = (off, off + width)
                off += width

    @property
    def where(self) -> str:
        return f"RLDS {self.name} ({self.path})"

    def _builder(self):
        import tensorflow_datasets as tfds  # heavy: only for RLDS

        try:
            if os.path.isdir(self.path):
                return tfds.builder_from_directory(self.path)
            return tfds.builder(self.path, data_dir=self.data_dir or None)
        except Exception as err:  # tfds raises many types for a missing/invalid dataset
            raise DataError(f"{self.where}: cannot open tfds dataset: {err}") from err

    def _decoders(self):
        import tensorflow_datasets as tfds  # heavy: only for RLDS

        return {"steps": {"observation": {self.image_key: tfds.decode.SkipDecoding()}}}

    def _episode_low_dim(self, steps, i: int) -> LowDim:
        where = f"{self.where} episode {i}"
        if hasattr(steps, "batch"):  # tf.data nested dataset -> one batch of all steps
            steps = next(iter(steps.batch(1 << 30)))
        elif not isinstance(steps, dict):  # data source: a sequence of step dicts -> stacked leaves
            steps = _stack_steps(list(steps))
        self._widths = {}
        out = {}
        for group, paths in (("state", self.state_paths), ("action", self.action_paths)):
            parts = [_as_2d(_get(steps, p, where)) for p in paths]
            self._widths[group] = [p.shape[1] for p in parts]
            out[group] = np.concatenate(parts, axis=1)
        n = len(out["action"])
        lang = _get(steps, self.language_key, where)
        lang = lang.numpy() if hasattr(lang, "numpy") else lang
        instruction = np.array([_text(s) for s in np.asarray(lang).reshape(n)], dtype=object)
        return LowDim(out["state"], out["action"], instruction, None)

    # ---- Source ---------------------------------------------------------------------------------------
    @property
    def num_episodes(self) -> int:
        return len(self._low)

    def episode_index(self, pos: int) -> int:
        return self._index[pos]

    def length(self, pos: int) -> int:
        return len(self._low[pos].action)

    def describe(self, pos: int) -> str:
        return f"{self.where} episode {self._index[pos]}"

    def instructions(self) -> list[str]:
        return sorted({s for low in self._low for s in low.instruction})

    def _read_low_dim(self, pos: int) -> LowDim:
        low = self._low[pos]
        where = self.describe(pos)
        return LowDim(
            check_array(low.state, self.state_dim, "state", where),
            check_array(low.action, self.action_dim, "action", where),
            low.instruction,
        )

    def _encoded_images(self, pos: int) -> list[bytes]:
        i = self._index[pos]
        if self.file_format == "array_record":
            src = self.__dict__.get("_data_source")
            if src is None:  # opened lazily inside each worker process
                src = self._builder().as_data_source(split=self.split, decoders=self._decoders())
                self.__dict__["_data_source"] = src
            steps = src[i]["steps"]
            images = [step["observation"][self.image_key] for step in steps]
        else:
            ds = self._builder().as_dataset(split=f"{self.split}[{i}:{i + 1}]", decoders=self._decoders())
            steps = next(iter(next(iter(ds))["steps"].batch(1 << 30)))
            images = list(steps["observation"][self.image_key].numpy())
        return images

    def frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        images = self._encoded_images(pos)
        if len(images) != self.length(pos):
            raise DataError(f"{self.describe(pos)}: {len(images)} images for {self.length(pos)} steps")
        try:
            return np.stack([np.asarray(Image.open(io.BytesIO(images[j])).convert("RGB")) for j in frame_idx])
        except OSError as err:
            raise DataError(f"{self.describe(pos)}: cannot decode image: {err}") from err

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_data_source", None)
        return state
