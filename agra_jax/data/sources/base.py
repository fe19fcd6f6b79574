"""The interface every dataset reader implements: episodes with random access to low-dim data and frames.

A source exposes ``E`` episodes (positions ``0..E-1``; ``episode_index(pos)`` is the dataset's own index)
with known lengths, so the window index is built from metadata and grain can shuffle globally. Low-dim
data (state, action, per-frame instruction) is read per episode and kept in a small per-process cache;
frames are decoded on demand for the requested frame indices only.
"""

from __future__ import annotations

import abc
import dataclasses
import threading
from collections import OrderedDict

import numpy as np

from agra_jax.data.config import DataError


@dataclasses.dataclass(frozen=True)
class LowDim:
    """One episode's low-dim data: ``state`` float32 ``[N, Ds]``, ``action`` float32 ``[N, Da]``,
    ``instruction`` ``[N]`` strings (the language instruction in force at each frame), ``timestamps``
    float64 ``[N]`` seconds into the episode's video (``None`` when frames are not stored by time)."""

    state: np.ndarray
    action: np.ndarray
    instruction: np.ndarray
    timestamps: np.ndarray | None = None


def check_array(x: np.ndarray, dim: int, what: str, where: str) -> np.ndarray:
    """Validate ``[N, dim]`` finite values; return float32. Errors name ``where`` (file and episode)."""
    x = np.asarray(x)
    if x.ndim != 2 or x.shape[1] != dim:
        raise DataError(f"{where}: {what} has shape {x.shape}, expected [N, {dim}] (from the dataset's metadata)")
    bad = ~np.isfinite(x)
    if bad.any():
        rows, cols = np.nonzero(bad)
        raise DataError(
            f"{where}: {what} holds {int(bad.sum())} non-finite value(s) (NaN/Inf), "
            f"first at frame {rows[0]} dim {cols[0]}"
        )
    return x.astype(np.float32)


class Source(abc.ABC):
    """A random-access episode reader. Subclasses fill the attributes in ``__init__``."""

    name: str
    state_dim: int
    action_dim: int
    fps: float
    key_slices: dict[str, tuple[int, int]]  # "state.<k>"/"action.<k>" -> [start, end) in the concatenated vector
    _cache_size: int = 8

    @property
    @abc.abstractmethod
    def num_episodes(self) -> int: ...

    @abc.abstractmethod
    def episode_index(self, pos: int) -> int:
        """The dataset's own episode index of position ``pos``."""

    @abc.abstractmethod
    def length(self, pos: int) -> int:
        """Number of frames of episode ``pos`` (from metadata, no decoding)."""

    @abc.abstractmethod
    def describe(self, pos: int) -> str:
        """``"<source> episode <i> (<file>)"`` for error messages."""

    @abc.abstractmethod
    def _read_low_dim(self, pos: int) -> LowDim: ...

    @abc.abstractmethod
    def frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        """Decode frames ``frame_idx`` (``[T]``, within ``[0, length)``) -> uint8 ``[T, h, w, 3]``."""

    @abc.abstractmethod
    def instructions(self) -> list[str]:
        """Every instruction string this source can emit (for the text-embedding vocabulary)."""

    def check_video(self, pos: int) -> None:
        """Cheap video check (header frame count >= episode length); default decodes the last frame."""
        n = self.length(pos)
        self.frames(pos, np.array([n - 1]))

    def low_dim(self, pos: int) -> LowDim:
        """Validated low-dim data of episode ``pos`` (thread-safe LRU cache; grain reads with threads)."""
        if "_low_dim_lock" not in self.__dict__:
            self.__dict__.setdefault("_low_dim_lock", threading.Lock())
        with self._low_dim_lock:
            cache = self.__dict__.setdefault("_low_dim_cache", OrderedDict())
            if pos in cache:
                cache.move_to_end(pos)
                return cache[pos]
        data = self._read_low_dim(pos)
        n = self.length(pos)
        if len(data.state) != n or len(data.action) != n or len(data.instruction) != n:
            raise DataError(
                f"{self.describe(pos)}: metadata says {n} frames but state/action/instruction have "
                f"{len(data.state)}/{len(data.action)}/{len(data.instruction)} rows"
            )
        with self._low_dim_lock:
            cache[pos] = data
            while len(cache) > self._cache_size:
                cache.popitem(last=False)
        return data

    def check(self, pos: int, videos: bool = True) -> None:
        """Raise ``DataError`` if episode ``pos`` is unreadable (low-dim data, and the video if asked)."""
        self.low_dim(pos)
        if videos:
            self.check_video(pos)

    def __getstate__(self):  # grain pickles sources into its workers: drop the cache
        state = dict(self.__dict__)
        state.pop("_low_dim_cache", None)
        state.pop("_low_dim_lock", None)
        return state
