"""Weight conversion between public PyTorch checkpoints and agra_jax parameter trees.

``load_torch(kind, path, **overrides) -> (module, variables)`` with ``kind`` one of
``"cosmos"`` (video DiT), ``"dinov2"``, ``"siglip"`` (target encoders), ``"wan_vae"``.
"""

from __future__ import annotations

import importlib
from typing import Any

_LOADERS = {
    "cosmos": "agra_jax.convert.cosmos",
    "dinov2": "agra_jax.convert.target_encoders",
    "siglip": "agra_jax.convert.target_encoders",
    "wan_vae": "agra_jax.convert.wan_vae",
}


def load_torch(kind: str, path: str, **overrides: Any):
    """Read PyTorch weights at ``path`` into ``(flax_module, variables)``; strict key mapping."""
    if kind not in _LOADERS:
        raise ValueError(f"unknown weights kind {kind!r}; choose one of {sorted(_LOADERS)}")
    module = importlib.import_module(_LOADERS[kind])
    loader = getattr(module, f"load_{kind}", None) or module.load
    return loader(path, **overrides)
