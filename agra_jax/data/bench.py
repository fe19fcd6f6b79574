"""Data-loader throughput for real-config windows: 17 frames every 3rd step, K=48 actions, 192x336.

``bench_data()`` writes a synthetic LeRobot v2.1 dataset (h264 or AV1, 256x320 source video, so the resize
is exercised) unless ``data_config`` is given, builds the training iterator and times ``num_batches``
batches after one warm-up batch. ``python -m agra_jax.bench data`` reports its result.
"""

from __future__ import annotations

import tempfile
import time

from agra_jax.data.pipeline import make_train_iterator
from agra_jax.data.synthetic import write_lerobot

REAL_WINDOW = {"num_frames": 17, "frame_stride": 3, "action_horizon": 48, "image_size": (192, 336)}


def bench_data(
    *,
    data_config=None,
    batch_size: int = 4,
    num_batches: int = 4,
    num_workers: int = 0,
    codec: str = "libx264",
    seed: int = 0,
) -> dict:
    """``{"samples_per_s", "samples_per_s_per_worker", "num_workers", "batch_size", "seconds", ...}``.

    ``num_workers=0`` decodes in the calling process (counted as one worker).
    """
    with tempfile.TemporaryDirectory() as tmp:
        if data_config is None:
            root = write_lerobot(f"{tmp}/bench", [120, 96, 150], codec=codec, size=(256, 320))
            data_config = {
                "sources": [{"name": "bench", "format": "lerobot", "path": root}],
                "norm": {"state": "identity", "action": "identity"},
                **REAL_WINDOW,
            }
        cfg = dict(data_config.to_dict() if hasattr(data_config, "to_dict") else data_config)
        cfg["num_workers"] = num_workers
        it = make_train_iterator(cfg, batch_size_per_process=batch_size, process_index=0, process_count=1, seed=seed)
        first = next(it)
        start = time.perf_counter()
        for _ in range(num_batches):
            next(it)
        seconds = time.perf_counter() - start
    rate = num_batches * batch_size / seconds
    return {
        "samples_per_s": rate,
        "samples_per_s_per_worker": rate / max(num_workers, 1),
        "num_workers": num_workers,
        "batch_size": batch_size,
        "seconds": seconds,
        "video_shape": tuple(first["video"].shape[1:]),
        "actions_shape": tuple(first["actions"].shape[1:]),
    }


if __name__ == "__main__":
    print(bench_data())
