"""A checkpoint's saved config: laid over today's base config, and compared with a rerun's config.

:func:`saved_config` reads the resolved config a checkpoint stores (``config`` item, JSON) back into a
ConfigDict; fields added since the checkpoint was written take their defaults. :func:`config_diff` lists
what a rerun changes (``model.lambda_agra: 0.1 -> 0.5``), leaving out :data:`MAY_CHANGE`: the fields that
only say how long, how often or on what hardware to run, which a resumed run may change freely.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import ml_collections

from agra_jax.config.base import base_config

# Fields a resumed run may change: run length and frequencies, profiling, where and how it computes (mesh,
# remat, attention kernel, compilation), logging, the loader's parallelism and the demo's evaluation.
MAY_CHANGE = (
    "train.num_steps",
    "train.stop_after",
    "train.resume_step",
    "train.checkpoint_every",
    "train.log_every",
    "train.keep_last",
    "train.keep_period",
    "train.profile_start",
    "train.profile_steps",
    "train.allow_config_change",
    "train.async_checkpoint",
    "train.loggers",
    "train.tensorboard",  # train.loggers' predecessor, in checkpoints written before it
    "train.compilation_cache",
    "train.fast_compile",
    "train.peak_tflops",
    "train.max_nonfinite",
    "model.video_remat",
    "model.head_remat",
    "model.attention_impl",
    "model.video_scan_unroll",
    "mesh.data",
    "mesh.fsdp",
    "mesh.tensor",
    "mesh.context",
    "mesh.rules",
    "data.num_workers",
    "data.read_threads",
    "data.prefetch",
    "toyworld.eval_splits",
    "toyworld.eval_episodes",
    "toyworld.eval_seed",
    "toyworld.execute_steps",
)


def saved_config(saved: Mapping) -> ml_collections.ConfigDict:
    """A checkpoint's saved config laid over today's :func:`base_config`: fields added since the
    checkpoint was written (e.g. ``model.video_scan_unroll``) take their defaults instead of failing."""
    merged = base_config().to_dict()

    def merge(into: dict, values: Mapping) -> None:
        for key, value in values.items():
            if isinstance(value, Mapping) and isinstance(into.get(key), dict):
                merge(into[key], value)
            else:
                into[key] = value

    merge(merged, saved)
    return ml_collections.ConfigDict(merged)


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, Mapping):
        out: dict[str, Any] = {}
        for key, value in tree.items():
            out.update(_flat(value, f"{prefix}{key}."))
        return out
    return {prefix[:-1]: tree}


def as_json(config) -> dict:
    """The config as the checkpoint stores it (JSON types: tuples become lists)."""
    text = config.to_json_best_effort() if hasattr(config, "to_json_best_effort") else json.dumps(config)
    return json.loads(text)


def config_diff(saved: Mapping, config, may_change: tuple[str, ...] = MAY_CHANGE) -> dict[str, tuple[Any, Any]]:
    """``{field: (saved value, new value)}`` over every leaf that differs, outside ``may_change`` (a field or a
    section prefix). ``saved`` is a checkpoint's stored config, laid over the base first (:func:`saved_config`),
    so a field added to the code since keeps its default on both sides. A field missing on one side shows as
    ``"<absent>"``."""
    old = _flat(as_json(saved_config(saved)))
    new = _flat(as_json(config))
    free = lambda key: any(key == f or key.startswith(f + ".") for f in may_change)  # noqa: E731
    out = {}
    for key in sorted(set(old) | set(new)):
        a, b = old.get(key, "<absent>"), new.get(key, "<absent>")
        if a != b and not free(key):
            out[key] = (a, b)
    return out


def format_diff(diff: Mapping[str, tuple[Any, Any]]) -> str:
    """One ``field: old -> new`` line per changed field."""
    return "\n".join(f"  {key}: {json.dumps(a)} -> {json.dumps(b)}" for key, (a, b) in diff.items())
