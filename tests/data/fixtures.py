"""Fixture writers for the data tests: LeRobot (``agra_jax.data.synthetic``), EgoDex, broken-file helpers.

No tests here; the other test_data_* files import these helpers.
"""

from __future__ import annotations

import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from agra_jax.data.synthetic import (
    frame_image,
    frame_table,
    write_video,
)  # noqa: F401


def rewrite_episode_parquet(root: str, ep: int, n: int, *, drop: str = "", action: np.ndarray | None = None) -> None:
    """Overwrite a v2.1 episode's parquet: drop a column or replace the actions."""
    table = frame_table(ep, n, 0, 5, 4, drop=drop)
    if action is not None:
        i = table.column_names.index("action")
        table = table.set_column(i, "action", pa.array(list(action), type=pa.list_(pa.float32())))
    pq.write_table(table, f"{root}/data/chunk-000/episode_{ep:06d}.parquet")


def egodex_pose(n: int, seed: int) -> dict[str, np.ndarray]:
    """Random SE(3) transforms ``[n, 4, 4]`` for the camera and every joint the 48-D action reads."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    names = ["camera"] + [
        f"{side}{j}"
        for side in ("left", "right")
        for j in (
            "Hand",
            "ThumbTip",
            "IndexFingerTip",
            "MiddleFingerTip",
            "RingFingerTip",
            "LittleFingerTip",
            "Forearm",
        )
    ]
    out = {}
    for name in names:
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, :3, :3] = Rotation.random(n, random_state=int(rng.integers(1 << 30))).as_matrix()
        T[:, :3, 3] = rng.normal(size=(n, 3))
        out[name] = T.astype(np.float32)
    return out


def write_egodex(root: str, task: str, k: int, n: int, codec: str = "libx264", description: str = "pour water") -> str:
    """One EgoDex-layout episode ``root/task/k.hdf5 + k.mp4``."""
    import h5py

    os.makedirs(f"{root}/{task}", exist_ok=True)
    with h5py.File(f"{root}/{task}/{k}.hdf5", "w") as f:
        f.create_dataset("camera/intrinsic", data=np.array([[736.6339, 0, 960], [0, 736.6339, 540], [0, 0, 1]]))
        for name, T in egodex_pose(n, seed=k).items():
            f.create_dataset(f"transforms/{name}", data=T)
        f.attrs["llm_description"] = description
        f.attrs["llm_description2"] = description + " back"
        f.attrs["which_llm_description"] = "1"
        f.attrs["llm_type"] = "reversible"
        f.attrs["task"] = task
    write_video(f"{root}/{task}/{k}.mp4", [frame_image(k, t) for t in range(n)], codec, fps=30)
    return f"{root}/{task}/{k}"
