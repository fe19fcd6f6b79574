"""Helpers for PyTorch-reference tests (randomising weights, shims for missing torchvision)."""

from __future__ import annotations

import types

import numpy as np


def randomize_(module, seed: int = 0, std: float = 0.08) -> None:
    """Give every parameter random values (norm weights around 1) so parity is not trivially zero."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=gen, dtype=torch.float32) * std
            if (
                name.endswith(("norm.weight", "norm_q.weight", "norm_k.weight", "gamma"))
                or ".norm" in name
                and p.ndim == 1
            ):
                p.copy_(1.0 + noise)
            else:
                p.copy_(noise)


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
