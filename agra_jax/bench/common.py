"""Shared benchmark helpers: wall-clock timing of device-synchronised calls and a stand-in dataset for configs
whose data is not on this machine (configs load through :mod:`agra_jax.config.loader`, as on every command line)."""

from __future__ import annotations

import logging
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

log = logging.getLogger("agra_jax.bench")


def time_calls(fn: Callable[[], Any], *, warmup: int = 1, iters: int = 5) -> dict[str, float]:
    """Run ``fn`` ``warmup`` times untimed (the first call compiles), then ``iters`` timed calls.

    ``fn`` must synchronise itself (``jax.block_until_ready`` / ``.item()``). Returns seconds:
    ``median_s`` (the figure reported), ``p90_s``, ``min_s``, ``mean_s``, ``first_s`` (the first warm-up
    call: compile + run unless compiled ahead) and the raw ``times``.
    """
    if iters < 1:
        raise ValueError(f"iters={iters}: need at least one timed call")
    first = None
    for i in range(max(warmup, 0)):
        t0 = time.perf_counter()
        fn()
        if i == 0:
            first = time.perf_counter() - t0
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return summarize(times, first)


def summarize(times: Sequence[float], first: float | None = None) -> dict[str, Any]:
    ordered = sorted(times)
    return {
        "median_s": statistics.median(times),
        "p90_s": ordered[min(len(ordered) - 1, math.ceil(0.9 * len(ordered)) - 1)],
        "min_s": min(times),
        "mean_s": statistics.fmean(times),
        "first_s": first,
        "times": list(times),
    }


def ensure_bench_data(config, workdir: str):
    """Make ``config`` buildable here: a config without datasets gets a small synthetic LeRobot dataset
    at its window and image size (identity normalisation); a ``text.kind=cache`` without a cache path
    uses hashed embeddings of the same shape; the toy world writes only a few episodes; the loader
    runs in-process. Step time does
    not depend on these values. Returns the (modified) config."""
    with config.unlocked():
        config.data.num_workers = 0  # the step benchmarks draw a single batch
        if "toyworld" in config and config.toyworld.enabled:
            config.toyworld.episodes = min(config.toyworld.episodes, 6)
        elif not config.data.sources:
            from agra_jax.data.synthetic import write_lerobot  # PyAV: not on the GPU image, and only here

            h, w = config.data.image_size
            need = config.data.num_frames * config.data.frame_stride + config.data.action_horizon
            root = os.path.join(workdir, "bench_data")
            if not os.path.exists(os.path.join(root, "meta", "info.json")):
                write_lerobot(root, [need + 8, need + 16], size=(h, w))
            config.data.sources = [{"name": "bench", "format": "lerobot", "path": root}]
            config.data.norm = (("state", "identity"), ("action", "identity"))
            config.data.stats_path = ""
            log.warning("config has no data.sources: benchmarking on a synthetic LeRobot dataset in %s", root)
        config.init.allow_random = True  # step time does not depend on the weights: start what is absent random
        if config.text.kind == "cache" and not config.text.path:
            config.text.kind = "hashed"
            log.warning("text.kind=cache without text.path: hashed text embeddings of the same shape")
    if "toyworld" in config and config.toyworld.enabled:
        from agra_jax.demo.recipe import prepare_toyworld_data  # the toy world's writer needs PyAV

        prepare_toyworld_data(config, workdir)
    return config
