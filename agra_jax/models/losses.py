"""Loss terms of the world action model (all fp32 scalars).

* :func:`video_flow_loss`: rectified-flow MSE on ``[B, T, h, w, C]`` latents; the condition frames'
  prediction is replaced by the ground-truth velocity, so they add 0 but count in the mean (Cosmos).
* :func:`masked_mse`: action flow loss over real (unpadded) action dims, ``sum / max(sum(mask), 1)``.
* :func:`agra_loss`: negative cosine (paper Eq. 7, ``x.y / (|x||y| + eps)``) between projected video
  tokens and the stop-gradient target, averaged over aligned layers, batch, latent frames and tokens.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from agra_jax.models.flow import velocity_target

F32 = jnp.float32


def video_flow_loss(velocity: jax.Array, x0: jax.Array, eps: jax.Array, condition_mask: jax.Array) -> jax.Array:
    """``velocity, x0, eps``: ``[B, T, h, w, C]``; ``condition_mask``: ``[B, T]`` (1 = clean frame)."""
    target = velocity_target(x0, eps)
    cond = condition_mask.astype(bool)[:, :, None, None, None]
    pred = jnp.where(cond, target, velocity.astype(F32))
    return jnp.mean(jnp.square(pred - target))


def drop_text(text: jax.Array, keep: jax.Array) -> jax.Array:
    """Zero the text embedding of samples with ``keep[b] == 0`` (Cosmos' conditioning dropout)."""
    return text * keep.astype(text.dtype)[:, None, None]


def masked_mse(pred: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean squared error over entries with ``mask == 1`` (GR00T's ``sum(mse * mask) / sum(mask)``)."""
    mask = mask.astype(F32)
    err = jnp.square(pred.astype(F32) - target.astype(F32)) * mask
    return jnp.sum(err) / jnp.maximum(jnp.sum(mask), 1.0)


def cosine(x: jax.Array, y: jax.Array, eps: float = 1e-8) -> jax.Array:
    """Paper Eq. 7 over the last axis: ``x.y / (|x| |y| + eps)``."""
    x, y = x.astype(F32), y.astype(F32)
    num = jnp.sum(x * y, axis=-1)
    return num / (jnp.linalg.norm(x, axis=-1) * jnp.linalg.norm(y, axis=-1) + eps)


def agra_loss(projected: jax.Array, target: jax.Array, eps: float = 1e-8) -> jax.Array:
    """``projected``: ``[K, B, T, h, w, Dd]`` (one slice per aligned layer); ``target``: ``[B, T, h, w, Dd]``.

    Returns ``-mean cos`` with ``stop_gradient`` on the target.
    """
    if projected.shape[1:] != target.shape:
        raise ValueError(f"AGRA target shape {target.shape} does not match projected tokens {projected.shape[1:]}")
    return -jnp.mean(cosine(projected, jax.lax.stop_gradient(target)[None], eps))
