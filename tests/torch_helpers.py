"""Helpers for PyTorch-reference tests (randomising weights, shims for missing torchvision)."""

from __future__ import annotations

import types

import numpy as np

from agra_jax.layouts import randomize_  # noqa: F401 (one copy: the layouts tool randomises the same way)


def torchvision_resize_shim():
    """diffusers' Cosmos forward calls ``torchvision.transforms.functional.resize(..., NEAREST)`` on the
    padding mask; PyPI's torchvision does not import beside the CPU torch here. For tensors that call
    is exactly ``torch.nn.functional.interpolate(mode="nearest")``, which this shim provides."""
    import torch

    def resize(tensor, size, interpolation=None):
        return torch.nn.functional.interpolate(tensor, size=list(size), mode="nearest")

    return types.SimpleNamespace(
        functional=types.SimpleNamespace(resize=resize),
        InterpolationMode=types.SimpleNamespace(NEAREST="nearest"),
    )


def to_numpy(t) -> np.ndarray:
    return t.detach().cpu().float().numpy()
