"""EgoDex (Apple, arXiv 2505.11709) human video: ``<root>/<task>/<k>.hdf5`` + ``<k>.mp4``, frame t <-> row t.

The HDF5 holds ``transforms/<joint>`` ``[N, 4, 4]`` SE(3) poses in the ARKit world frame (including
``transforms/camera``), ``camera/intrinsic`` and language attributes. We turn hand poses into a 48-D vector
(H-RDT's representation), every pose expressed in the camera frame of its own time step
(``inv(T_world_cam) @ T_world_joint``):

    per hand (left, then right), 24 values:
      [0:3]   wrist (``<side>Hand``) position xyz
      [3:9]   wrist 6-D rotation: first column of R, then second column (R[:, 0], R[:, 1])
      [9:24]  fingertip positions xyz of thumb, index, middle, ring, little (``<side><Finger>Tip``)

``state[t]`` is this vector at frame t; ``action[t]`` is the vector at frame t+1 (the next hand pose;
the last frame repeats itself). Instruction: ``llm_description``, or ``llm_description2`` when
``llm_type == "reversible"`` and ``which_llm_description != "1"`` (EgoDex's rule); else the ``task`` attribute.
"""

from __future__ import annotations

import glob
import os

import numpy as np

from agra_jax.data.config import DataError, SourceConfig
from agra_jax.data.sources.base import LowDim, Source, check_array
from agra_jax.data.video import decode_at, video_info

FINGERS = ("Thumb", "IndexFinger", "MiddleFinger", "RingFinger", "LittleFinger")
HAND_JOINTS = ("Hand",) + tuple(f"{f}Tip" for f in FINGERS)
ACTION_DIM = 48
EGODEX_FPS = 30.0


def hand_vector(transforms: dict[str, np.ndarray]) -> np.ndarray:
    """``{joint: [N,4,4]}`` world poses (with ``camera``) -> float32 ``[N, 48]`` in the per-step camera frame."""
    cam_inv = np.linalg.inv(transforms["camera"].astype(np.float64))
    parts = []
    for side in ("left", "right"):
        rel = {j: cam_inv @ transforms[f"{side}{j}"].astype(np.float64) for j in HAND_JOINTS}
        wrist = rel["Hand"]
        parts += [wrist[:, :3, 3], wrist[:, :3, 0], wrist[:, :3, 1]]
        parts += [rel[f"{f}Tip"][:, :3, 3] for f in FINGERS]
    return np.concatenate(parts, axis=1).astype(np.float32)


def _attr(attrs, key: str) -> str:
    v = attrs.get(key, "")
    return v.decode() if isinstance(v, bytes) else str(v)


def instruction_of(attrs) -> str:
    if _attr(attrs, "llm_type") == "reversible" and _attr(attrs, "which_llm_description") not in ("", "1"):
        text = _attr(attrs, "llm_description2")
    else:
        text = _attr(attrs, "llm_description")
    return text or _attr(attrs, "task")


class EgoDexSource(Source):
    """All ``*.hdf5`` files under ``cfg.path`` (recursively) that have a sibling ``.mp4``."""

    def __init__(self, cfg: SourceConfig):
        import h5py  # heavy: only for EgoDex

        self.name, self.root = cfg.name, cfg.path
        self.fps, self.state_dim, self.action_dim = EGODEX_FPS, ACTION_DIM, ACTION_DIM
        self.key_slices = {}
        for group in ("state", "action"):
            for h, side in enumerate(("left", "right")):
                o = 24 * h
                self.key_slices |= {
                    f"{group}.{side}_wrist_pos": (o, o + 3),
                    f"{group}.{side}_wrist_rot6d": (o + 3, o + 9),
                    f"{group}.{side}_fingertips": (o + 9, o + 24),
                }
        files = sorted(glob.glob(os.path.join(self.root, "**", "*.hdf5"), recursive=True))
        if not files:
            raise DataError(f"{self.root}: no EgoDex *.hdf5 episodes found")
        if cfg.episodes:
            files = [files[i] for i in cfg.episodes]
        self._files, self._lengths, self._text = files, [], []
        for f in files:
            try:
                with h5py.File(f, "r") as h:
                    if "transforms/camera" not in h:
                        raise DataError(f"{self.name} episode {f}: missing transforms/camera")
                    self._lengths.append(int(h["transforms/camera"].shape[0]))
                    self._text.append(instruction_of(h.attrs))
            except OSError as err:
                raise DataError(f"{self.name} episode {f}: cannot open HDF5: {err}") from err

    @property
    def num_episodes(self) -> int:
        return len(self._files)

    def episode_index(self, pos: int) -> int:
        return pos

    def length(self, pos: int) -> int:
        return self._lengths[pos]

    def describe(self, pos: int) -> str:
        return f"{self.name} episode {pos} ({self._files[pos]})"

    def instructions(self) -> list[str]:
        return sorted(set(self._text))

    def _read_low_dim(self, pos: int) -> LowDim:
        import h5py  # heavy: only for EgoDex

        where = self.describe(pos)
        names = ["camera"] + [f"{s}{j}" for s in ("left", "right") for j in HAND_JOINTS]
        with h5py.File(self._files[pos], "r") as h:
            missing = [n for n in names if f"transforms/{n}" not in h]
            if missing:
                raise DataError(f"{where}: missing transforms {missing}")
            transforms = {n: np.asarray(h[f"transforms/{n}"]) for n in names}
        for n, T in transforms.items():
            check_array(T.reshape(len(T), -1), 16, f"transforms/{n}", where)
        state = check_array(hand_vector(transforms), ACTION_DIM, "hand pose", where)
        action = np.concatenate([state[1:], state[-1:]], axis=0)
        n = len(state)
        return LowDim(state, action, np.array([self._text[pos]] * n, dtype=object), np.arange(n) / self.fps)

    def frames(self, pos: int, frame_idx: np.ndarray) -> np.ndarray:
        video = self._files[pos][: -len(".hdf5")] + ".mp4"
        if not os.path.exists(video):
            raise DataError(f"{self.describe(pos)}: missing video {video}")
        ts = np.asarray(frame_idx, np.float64) / self.fps
        return decode_at(video, ts, self.fps, where=f"{self.describe(pos)}: ")

    def check_video(self, pos: int) -> None:
        video = self._files[pos][: -len(".hdf5")] + ".mp4"
        frames, *_ = video_info(video, where=f"{self.describe(pos)}: ") if os.path.exists(video) else (0,)
        if frames and frames < self.length(pos):
            raise DataError(f"{self.describe(pos)}: video {video} has {frames} frames < {self.length(pos)} poses")
        super().check_video(pos)
