"""A converted-weights directory: ``meta.json`` (kind + module config) and ``params/`` (orbax).

Written by ``python -m agra_jax.convert to-jax``; read by the training config's ``init.*`` fields,
which also accept the original PyTorch files directly (converted on the fly).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from agra_jax.config.errors import MissingPathError


def save_converted(out_dir: str, kind: str, config: Any, params: Any) -> None:
    out_dir = os.path.abspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    cfg = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)
    with open(os.path.join(out_dir, "meta.json"), "w") as fh:
        json.dump({"kind": kind, "config": cfg}, fh, indent=2, default=list)
    checkpointer = ocp.StandardCheckpointer()
    checkpointer.save(os.path.join(out_dir, "params"), jax.tree_util.tree_map(np.asarray, params), force=True)
    checkpointer.wait_until_finished()


def is_converted(path: str) -> bool:
    return os.path.isfile(os.path.join(path, "meta.json")) and os.path.isdir(os.path.join(path, "params"))


def load_converted(path: str, expected_kind: str | None = None) -> tuple[str, dict, Any]:
    """``(kind, config dict, params)`` from a ``to-jax`` directory, on the default device."""
    if not is_converted(path):
        raise MissingPathError(f"{path} is not a converted-weights directory (needs meta.json and params/)")
    with open(os.path.join(path, "meta.json")) as fh:
        meta = json.load(fh)
    if expected_kind is not None and meta["kind"] != expected_kind:
        raise ValueError(f"{path} holds {meta['kind']!r} weights, expected {expected_kind!r}")
    params = ocp.StandardCheckpointer().restore(os.path.join(os.path.abspath(path), "params"))
    return meta["kind"], meta["config"], params
