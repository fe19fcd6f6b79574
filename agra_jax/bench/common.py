"""Shared benchmark helpers: wall-clock timing of device-synchronised calls and config loading with
``--config.a.b=value`` overrides."""

from __future__ import annotations

import ast
import importlib.util
import math
import os
import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any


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


def _parse_value(text: str) -> Any:
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_overrides(config, overrides: Sequence[str]):
    """Apply ``--config.a.b=value`` (or ``a.b=value``) strings to a (locked) ml_collections config."""
    for item in overrides:
        key, sep, value = item.removeprefix("--").removeprefix("config.").partition("=")
        if not sep:
            raise ValueError(f"override {item!r}: expected --config.a.b=value")
        *path, leaf = key.split(".")
        node = config
        for part in path:
            if part not in node:
                raise ValueError(f"override {item!r}: config has no field {part!r}")
            node = node[part]
        if leaf not in node:
            raise ValueError(f"override {item!r}: config has no field {key!r}")
        old = node[leaf]
        new = _parse_value(value)
        if isinstance(old, str) and not isinstance(new, str):
            new = value
        if isinstance(old, float) and isinstance(new, int):
            new = float(new)
        with config.unlocked() if hasattr(config, "unlocked") else _null():
            node[leaf] = new
    return config


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def load_config(spec: str, overrides: Sequence[str] = ()):
    """``configs/demo.py[:arg]`` -> the config from its ``get_config(arg)``, with ``overrides`` applied."""
    path, _, arg = spec.partition(":")
    if not os.path.exists(path):
        raise FileNotFoundError(f"config file {path} not found")
    module_spec = importlib.util.spec_from_file_location(f"bench_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(module_spec)
    module_spec.loader.exec_module(module)
    return apply_overrides(module.get_config(arg or None), overrides)
