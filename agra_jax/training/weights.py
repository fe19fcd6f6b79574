"""Reading pretrained weights into a run (``init.video_dit``, ``init.vae``, ``init.target``), checked.

A path is a PyTorch file / directory (converted on the fly by :func:`agra_jax.convert.load_torch`, strict) or
a ``python -m agra_jax.convert to-jax`` directory. :func:`load_checked` fails, naming the field and the path,
when the weights are of another kind (the loader's own error, with what the directory's ``config.json``
says it holds) or another width / depth than the configured module: the first tensor whose shape differs,
and the architecture fields that differ.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import numpy as np

from agra_jax.config.errors import ConfigError
from agra_jax.convert import load_torch
from agra_jax.convert.jax_params import is_converted, load_converted
from agra_jax.training.mesh import unbox

# Fields that do not change the parameter tree (compute choices, input resolution): ignored when matching configs.
COMPUTE_FIELDS = {"dtype", "param_dtype", "remat", "attention_impl", "qk_norm_eps", "scan_unroll", "image_size"}
KIND_NAMES = {
    "cosmos": "Cosmos-Predict2.5 video DiT",
    "wan_vae": "Wan2.1 VAE",
    "dinov2": "DINOv2 encoder",
    "siglip": "SigLIP vision encoder",
}


def _holds(path: str) -> str:
    """What a weights directory says it holds (its config.json / meta.json), for error messages."""
    directory = path if os.path.isdir(path) else os.path.dirname(path)
    for name, keys in (("meta.json", ("kind",)), ("config.json", ("_class_name", "architectures", "model_type"))):
        try:
            with open(os.path.join(directory, name)) as fh:
                meta = json.load(fh)
        except (OSError, ValueError):
            continue
        for key in keys:
            if meta.get(key):
                return f" ({name} says {key}={meta[key]!r})"
    return ""


def load_weights(kind: str, path: str, field: str, **overrides: Any) -> tuple[dict, Any]:
    """``(config dict, params)`` of the weights at ``path``; ``overrides`` go to the PyTorch loader
    (``param_dtype="float32"`` keeps the file's values exact; the caller casts to the run's dtype)."""
    try:
        if is_converted(path):
            _, cfg, params = load_converted(path, expected_kind=kind)
            return cfg, params
        module, variables = load_torch(kind, path, **overrides)
    except (ValueError, KeyError) as err:  # KeyMapError is a ValueError
        raise ConfigError(f"{field}={path} is not a {KIND_NAMES[kind]} checkpoint{_holds(path)}:\n{err}") from err
    return dataclasses.asdict(module.cfg), variables["params"]


def _norm(v: Any) -> Any:
    return tuple(_norm(x) for x in v) if isinstance(v, list | tuple) else v


def first_mismatch(loaded: Any, expected: Any) -> str | None:
    """The first tensor (by name) that one tree lacks or whose shape differs, described; None when they match."""
    a = {jax.tree_util.keystr(p): np.shape(x) for p, x in jax.tree_util.tree_leaves_with_path(loaded)}
    b = {jax.tree_util.keystr(p): tuple(x.shape) for p, x in jax.tree_util.tree_leaves_with_path(unbox(expected))}
    for name in sorted(set(a) | set(b)):
        if name not in b:
            return f"{name} {a[name]} is not in the configured module"
        if name not in a:
            return f"{name} {b[name]} is missing from the file"
        if tuple(a[name]) != b[name]:
            return f"{name} has shape {tuple(a[name])} in the file, {b[name]} in the configured module"
    return None


def check_architecture(field: str, path: str, loaded_cfg: dict, params: Any, expected_cfg: Any, abstract: Any):
    """Fail naming ``path``, the first mismatching tensor and the differing fields when the weights do not fit the
    configured module (``expected_cfg``, whose parameter shapes are ``abstract``)."""
    want = dataclasses.asdict(expected_cfg)
    diff = {
        k: (loaded_cfg[k], want[k])
        for k in want
        if k in loaded_cfg and k not in COMPUTE_FIELDS and _norm(loaded_cfg[k]) != _norm(want[k])
    }
    tensor = first_mismatch(params, abstract)
    if diff or tensor:
        raise ConfigError(
            f"{field}={path} does not match the configured architecture: "
            + (f"first mismatching tensor {tensor}; " if tensor else "")
            + (f"fields (file, config): {diff}" if diff else "")
        )


def load_checked(kind: str, path: str, field: str, expected_cfg: Any, abstract: Any, **overrides: Any) -> Any:
    """The params at ``path`` after :func:`check_architecture` against ``expected_cfg`` / ``abstract``."""
    cfg, params = load_weights(kind, path, field, **overrides)
    check_architecture(field, path, cfg, params, expected_cfg, abstract)
    return params
