"""PyTorch reference of the AGRA (REPA) projector, twin of ``agra_jax.models.projector.AGRAProjector``:
one ``Linear-SiLU-Linear-SiLU-Linear`` per aligned layer (keys ``projectors.{k}.{0,2,4}``)."""

from __future__ import annotations

import torch
from torch import nn


def build_mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """REPA's ``build_mlp``; xavier-uniform weights and zero biases (SiT init)."""
    mlp = nn.Sequential(
        nn.Linear(in_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden), nn.SiLU(), nn.Linear(hidden, out_dim)
    )
    for m in mlp:
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
    return mlp


class AGRAProjector(nn.Module):
    def __init__(self, num_layers: int, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.projectors = nn.ModuleList(build_mlp(in_dim, hidden, out_dim) for _ in range(num_layers))

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        """``hidden [K, ..., D]`` -> ``[K, ..., out_dim]``."""
        return torch.stack([p(h) for p, h in zip(self.projectors, hidden, strict=True)])
