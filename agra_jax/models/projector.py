"""REPA / AGRA projector (Flax Linen), twin of ``agra_jax.torch_ref.projector.AGRAProjector``.

One MLP per aligned video layer, ``Linear(D -> P) - SiLU - Linear(P -> P) - SiLU - Linear(P -> Dd)``
applied per token to the raw block output (no norm first), as in REPA's ``build_mlp``. The per-layer
MLPs are stacked under ``nn.vmap``: ``hidden [K, ..., D] -> [K, ..., Dd]``. Init: xavier-uniform
kernels, zero biases (SiT ``initialize_weights``).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from agra_jax.models.layers import TokenDense


class _MLP(nn.Module):
    hidden: int
    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.dtype)
        init = nn.initializers.xavier_uniform()

        def linear(features, name, axes):
            return TokenDense(
                features,
                dtype=dtype,
                kernel_init=nn.with_logical_partitioning(init, axes),
                bias_init=nn.with_logical_partitioning(nn.initializers.zeros, (axes[1],)),
                name=name,
            )

        h = nn.silu(linear(self.hidden, "linear_1", ("embed", "mlp"))(x.astype(dtype)))
        h = nn.silu(linear(self.hidden, "linear_2", ("mlp", "mlp_out"))(h))
        return linear(self.features, "linear_3", ("mlp_out", "target"))(h).astype(jnp.float32)


class AGRAProjector(nn.Module):
    """``num_layers`` projectors ``D -> hidden -> hidden -> features``; input ``[num_layers, ..., D]``."""

    num_layers: int
    hidden: int
    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, hidden: jax.Array) -> jax.Array:
        if hidden.shape[0] != self.num_layers:
            raise ValueError(f"projector input needs {self.num_layers} aligned layers on axis 0, got {hidden.shape}")
        stacked = nn.vmap(
            _MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=0,
            metadata_params={nn.PARTITION_NAME: "aligned_layers"},
        )
        return stacked(self.hidden, self.features, self.dtype, name="mlp")(hidden)
