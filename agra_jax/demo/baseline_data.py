"""The pixel baseline's training windows: the demo's dataset through the data pipeline's own window builder
(``agra_jax.data.pipeline.open_mixture`` + ``agra_jax.data.windows.make_window``), decoded once into memory.

Every window of every episode, current frame only (``data.num_frames = 1``): ``image`` uint8 ``[N, H, W, 3]``,
``state`` float32 ``[N, Ds]`` and ``actions`` / ``action_mask`` float32 ``[N, K, Da]`` normalised and masked as
the pipeline's batch contract says, ``instruction_id`` int32 ``[N]`` (rows of ``vocab``). The whole set of the
demo (200 episodes, ~5,200 windows) is ~100 MB; batches are then draws of rows (``batch_rows``), a function of
``(seed, step)`` alone, so a resumed run continues the same stream without an iterator state.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.data.normalize import Normalizer
from agra_jax.data.pipeline import open_mixture
from agra_jax.data.windows import make_window, window_index

FIELDS = ("image", "state", "actions", "action_mask", "instruction_id")


def resolved_data_config(config, workdir: str) -> dict:
    """``config.data`` with ``{workdir}`` filled in and one frame per window (the current one)."""
    data = config.data.to_dict()
    data["stats_path"] = data["stats_path"].replace("{workdir}", workdir)
    data["sources"] = [dict(s, path=s["path"].replace("{workdir}", workdir)) for s in data["sources"]]
    data["num_frames"] = 1
    return data


class _EpisodeFrames:
    """A source whose ``frames`` decodes each episode whole once and serves rows from it (windows are read in
    episode order); everything else is the wrapped source's."""

    def __init__(self, source):
        self._source, self._pos, self._frames = source, None, None

    def __getattr__(self, name):
        return getattr(self._source, name)

    def frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        if pos != self._pos:
            self._pos, self._frames = pos, self._source.frames(pos, np.arange(self._source.length(pos)))
        return self._frames[np.asarray(frame_idx)]


@dataclasses.dataclass
class Windows:
    arrays: dict[str, np.ndarray]  # FIELDS, each [N, ...]
    vocab: list[str]  # instruction_id -> instruction
    normalizer: Normalizer  # the source's (state and action)
    text: np.ndarray  # float32 [len(vocab), L, D]: hashed rows of vocab

    def __len__(self) -> int:
        return len(self.arrays["state"])


def load_windows(data_config: dict, text_tokens: int, text_dim: int) -> Windows:
    """All windows of the (single-source) mixture ``data_config``, in memory."""
    mix = open_mixture(data_config)
    source, normalizer = _EpisodeFrames(mix.sources[0]), mix.normalizers[0]
    ids = mix.instruction_ids
    rows = [
        make_window(source, normalizer, mix.spec, int(p), int(t), 0, ids)
        for p, t in window_index(source, mix.positions[0])
    ]
    arrays = {k: np.stack([r["video" if k == "image" else k] for r in rows]) for k in FIELDS}
    arrays["image"] = arrays["image"][:, 0]  # the current frame of [N, 1, H, W, 3]
    return Windows(arrays, mix.vocab, normalizer, hashed_text_table(mix.vocab, text_tokens, text_dim))


def batch_rows(n: int, batch: int, seed: int, step: int) -> np.ndarray:
    """Row indices of training batch ``step`` (uniform draws with replacement, seeded by ``(seed, step)``)."""
    return np.random.default_rng((seed, step)).integers(0, n, batch)
