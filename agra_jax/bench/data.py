"""Loader throughput against what the train step consumes.

``bench_data`` times real-config windows (17 frames every 3rd step, K=48 actions, 192x336) from a synthetic
LeRobot v2.1 dataset (256x320 source video, so the resize is exercised) or the config's own sources;
``bench_loader`` compares its samples/s with a consumption rate:
either given (``consume``, e.g. the ``samples/s`` of ``python -m agra_jax.bench train``) or the rate
the config's step would consume per accelerator at ``target_mfu`` of ``peak_tflops``
(``target_mfu * peak / analytic FLOPs per sample``). The goal is a ratio >= 1.5.
"""

from __future__ import annotations

import tempfile
import time
from typing import Any

from agra_jax.bench.common import ensure_bench_data
from agra_jax.data.pipeline import make_train_iterator
from agra_jax.data.synthetic import write_lerobot
from agra_jax.training.task import build_task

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


def consumption_at_mfu(config, *, target_mfu: float = 0.55, peak_tflops: float = 989.0) -> float:
    """Samples/s one accelerator consumes running ``config``'s step at ``target_mfu`` (analytic FLOPs)."""
    with tempfile.TemporaryDirectory() as tmp:
        task = build_task(ensure_bench_data(config, tmp), tmp)
        flops = task.flops_per_step(1)
    return target_mfu * peak_tflops * 1e12 / flops


def bench_loader(
    config=None,
    *,
    consume: float | None = None,
    batch_size: int = 4,
    num_batches: int = 4,
    num_workers: int = 0,
    target_mfu: float = 0.55,
    peak_tflops: float = 989.0,
) -> dict[str, Any]:
    """``bench_data`` result plus ``consume_samples_per_s``, ``ratio`` and ``workers_for_1.5x``."""
    data_config = config.data if config is not None and config.data.sources else None
    result = bench_data(
        data_config=data_config, batch_size=batch_size, num_batches=num_batches, num_workers=num_workers
    )
    if consume is None and config is not None:
        consume = consumption_at_mfu(config, target_mfu=target_mfu, peak_tflops=peak_tflops)
        result["consume_basis"] = f"one accelerator at {100 * target_mfu:.0f} % MFU of {peak_tflops:.0f} TFLOP/s"
    elif consume is not None:
        result["consume_basis"] = "given"
    if consume is not None:
        result["consume_samples_per_s"] = consume
        result["ratio"] = result["samples_per_s"] / consume
        per_worker = result["samples_per_s_per_worker"]
        result["workers_for_1.5x"] = int(-(-1.5 * consume // per_worker))
    return result


def format_loader(r: dict) -> str:
    lines = [
        f"loader: {r['samples_per_s']:.2f} samples/s with {r['num_workers']} workers "
        f"({r['samples_per_s_per_worker']:.2f} per worker), batch {r['batch_size']}, video {r['video_shape']}, "
        f"actions {r['actions_shape']}"
    ]
    if "ratio" in r:
        lines.append(
            f"step consumes {r['consume_samples_per_s']:.2f} samples/s ({r['consume_basis']}): ratio {r['ratio']:.2f} "
            f"(goal >= 1.5; ~{r['workers_for_1.5x']} workers at this per-worker rate)"
        )
    return "\n".join(lines)
