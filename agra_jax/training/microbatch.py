"""The frozen encoders a few samples per device at a time: ``map_per_device(fn, x, samples)``.

The VAE encoder and the AGRA target encoder run forward only, on every sample of the batch at full resolution.
At the real recipe's 8 samples per chip the VAE alone kept four ``f32[136, 192, 336, 96]`` norm copies live
(15.4 GB per v5p chip) and its convolutions were the slowest ops of the step to compile (libtpu retried each
of them, 2026-12-22, docs/performance.md). ``map_per_device`` runs ``fn`` under ``lax.map`` on ``samples``
samples of every batch shard per iteration: ``[B, ...]`` (``B = S x k x samples`` over ``S`` batch shards, the
mesh's ``data x fsdp``) -> ``[k, S x samples, ...]`` by a shard-local reshape and transpose (no communication),
one call per row, and back. The encoders have no op across samples, so each sample's result is the one
``fn(x)`` gives it. ``samples <= 0``, or a per-device batch of at most ``samples``: ``fn(x)`` in one call.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.config.errors import ConfigError

BATCH_AXES = ("data", "fsdp")


def batch_shards() -> int:
    """``data x fsdp`` of the mesh being traced under (``jax.set_mesh``), 1 without one."""
    mesh = jax.sharding.get_abstract_mesh()
    if mesh.empty:
        return 1
    sizes = dict(zip(mesh.axis_names, mesh.axis_sizes, strict=True))
    return int(np.prod([sizes.get(a, 1) for a in BATCH_AXES]))


def _constrain(x: jax.Array) -> jax.Array:
    """Keep axis 1 (the rows of one iteration) on the batch axes."""
    return nn.with_logical_constraint(x, (None, "activation_batch", *([None] * (x.ndim - 2))))


def map_per_device(fn: Callable[[jax.Array], jax.Array], x: jax.Array, samples: int, field: str) -> jax.Array:
    """``fn: [b, ...] -> [b, ...]`` applied to ``x [B, ...]`` ``samples`` samples per batch shard at a time (module
    doc); ``field`` names the config field in the error when the per-device batch is not a multiple."""
    shards = batch_shards()
    b = x.shape[0]
    if samples <= 0 or b % shards or b // shards <= samples:
        return fn(x)
    per_device = b // shards
    if per_device % samples:
        raise ConfigError(f"{field}={samples} does not divide the per-device batch {per_device} ({b} over {shards})")
    k = per_device // samples

    def to_rows(a: jax.Array) -> jax.Array:  # [S*k*m, ...] -> [k, S*m, ...]
        a = jnp.swapaxes(a.reshape(shards, k, samples, *a.shape[1:]), 0, 1)
        return _constrain(a.reshape(k, shards * samples, *a.shape[3:]))

    def from_rows(a: jax.Array) -> jax.Array:  # [k, S*m, ...] -> [S*k*m, ...]
        a = jnp.swapaxes(_constrain(a).reshape(k, shards, samples, *a.shape[2:]), 0, 1)
        return a.reshape(b, *a.shape[3:])

    return from_rows(jax.lax.map(fn, to_rows(x)))
