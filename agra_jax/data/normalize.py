"""Per-dimension statistics and normalisation of states and actions (per key modes), with the inverse.

Stats per source and group (``state``/``action``): ``min, max, q01, q99, mean, std`` (population std)
over every frame of every episode, on the vectors the source emits. Modes, per dimension:

- ``minmax``:   ``2 (x - min) / (max - min) - 1``        -> [-1, 1]
- ``q99``:      ``2 (x - q01) / (q99 - q01) - 1`` clipped to [-1, 1] (the clip is not inverted)
- ``mean_std``: ``(x - mean) / std``
- ``identity``: ``x``

A dimension with (near) zero range or std keeps scale 1, so constant dims map to 0 (minmax/q99/mean_std).
The JSON file: ``{"format": "agra_jax.stats/1", "sources": {name: {"state": {stat: [D]}, "action": ...,
"num_frames": N}}}``; training copies it into the workdir and every checkpoint's assets.
"""

from __future__ import annotations

import json
import os

import numpy as np

from agra_jax.data.config import DataError

STATS = ("min", "max", "q01", "q99", "mean", "std")
FORMAT = "agra_jax.stats/1"
_EPS = 1e-8


def compute_stats(x: np.ndarray) -> dict[str, list[float]]:
    """``[N, D]`` -> ``{stat: [D]}`` (float64 arithmetic)."""
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise DataError(f"cannot compute stats of an array of shape {x.shape}")
    q01, q99 = np.quantile(x, [0.01, 0.99], axis=0)
    values = {"min": x.min(0), "max": x.max(0), "q01": q01, "q99": q99, "mean": x.mean(0), "std": x.std(0)}
    return {k: v.tolist() for k, v in values.items()}


def save_stats(path: str, stats: dict[str, dict]) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump({"format": FORMAT, "sources": stats}, f, indent=1)


def load_stats(path: str) -> dict[str, dict]:
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError as err:
        raise DataError(f"normalisation stats file {path} not found: run `python -m agra_jax.data.stats`") from err
    if data.get("format") != FORMAT:
        raise DataError(f"{path}: not an agra_jax stats file (format {data.get('format')!r}, expected {FORMAT!r})")
    return data["sources"]


class Normalizer:
    """Affine per-dimension normaliser of one source: ``y = (x - offset) / scale`` (then clip where q99)."""

    def __init__(
        self,
        stats: dict | None,
        modes: dict[str, str],
        dims: dict[str, int],
        key_slices: dict[str, tuple[int, int]],
        where: str = "",
    ):
        self.offset, self.scale, self.clip = {}, {}, {}
        for group, dim in dims.items():
            per_dim = np.array([modes.get(group, "identity")] * dim, dtype=object)
            for key, mode in modes.items():
                if key.startswith(group + "."):
                    if key not in key_slices:
                        raise DataError(
                            f"{where}: norm key {key!r} is not a sub-key of this source ({sorted(key_slices)})"
                        )
                    s, e = key_slices[key]
                    per_dim[s:e] = mode
            off, scale = np.zeros(dim), np.ones(dim)
            if (per_dim != "identity").any():
                if not stats or group not in stats:
                    raise DataError(f"{where}: no normalisation stats for {group!r} (needed by modes {set(per_dim)})")
                st = {k: np.asarray(v, np.float64) for k, v in stats[group].items()}
                if len(st["min"]) != dim:
                    raise DataError(f"{where}: {group} stats have {len(st['min'])} dims, the data has {dim}; recompute")
                for mode, lo, hi in (("minmax", "min", "max"), ("q99", "q01", "q99")):
                    m = per_dim == mode
                    off[m] = (st[lo][m] + st[hi][m]) / 2
                    scale[m] = (st[hi][m] - st[lo][m]) / 2
                m = per_dim == "mean_std"
                off[m], scale[m] = st["mean"][m], st["std"][m]
            scale[scale < _EPS] = 1.0
            self.offset[group], self.scale[group] = off, scale
            self.clip[group] = per_dim == "q99"

    def normalize(self, group: str, x: np.ndarray) -> np.ndarray:
        y = (np.asarray(x, np.float64) - self.offset[group]) / self.scale[group]
        y = np.where(self.clip[group], np.clip(y, -1.0, 1.0), y)
        return y.astype(np.float32)

    def unnormalize(self, group: str, y: np.ndarray) -> np.ndarray:
        """Inverse transform (inference): ``x = y * scale + offset`` on the unpadded ``[..., D]``."""
        return (np.asarray(y, np.float64) * self.scale[group] + self.offset[group]).astype(np.float32)
