"""Flow-matching conventions, noise-level sampling and the Euler sampler (one convention everywhere).

Convention (paper, both branches): ``tau = 1`` is pure noise, ``x_tau = (1 - tau) x + tau eps``,
velocity target ``eps - x``. Integrating from ``tau = 1`` to ``0``: ``x <- x - dtau * v``.

* Video sigma: Cosmos-Predict2.5's shifted logit-normal on the 1000-step training grid
  (``u ~ sigmoid(N(0, 1))``, ``idx = floor(1000 u)``, ``s = 1 - idx / 1000``,
  ``sigma = shift s / (1 + (shift - 1) s)``), one sigma per sample.
* Action tau: GR00T's ``u ~ Beta(1.5, 1)`` put on the high-noise side with the 0.999 cap of
  GR00T N1.6 (``t_data = s (1 - u)``), translated once into our direction:
  ``tau = 1 - s (1 - u)`` in ``[1 - s, 1]``. Buckets: ``min(floor(tau * 1000), 999)``.

Every sampler takes an explicit ``jax.random`` key; the losses accept the drawn values directly.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

F32 = jnp.float32


def _expand(t: jax.Array, like: jax.Array) -> jax.Array:
    """Broadcast a per-sample (or per-frame) ``t`` over the trailing axes of ``like``."""
    t = jnp.asarray(t, F32)
    return t.reshape(t.shape + (1,) * (like.ndim - t.ndim))


def interpolate(x: jax.Array, eps: jax.Array, tau: jax.Array) -> jax.Array:
    """``(1 - tau) x + tau eps``; ``tau`` has the leading shape of ``x`` (e.g. ``[B]`` or ``[B, T]``)."""
    t = _expand(tau, x)
    return (1.0 - t) * x.astype(F32) + t * eps.astype(F32)


def velocity_target(x: jax.Array, eps: jax.Array) -> jax.Array:
    return eps.astype(F32) - x.astype(F32)


def shifted_sigma(u: jax.Array, shift: float = 5.0, num_train_timesteps: int = 1000) -> jax.Array:
    """Map ``u`` in [0, 1) onto the shifted training grid: ``sigma = shift s / (1 + (shift - 1) s)``."""
    idx = jnp.floor(num_train_timesteps * jnp.asarray(u, F32))
    idx = jnp.clip(idx, 0, num_train_timesteps - 1)
    s = 1.0 - idx / num_train_timesteps
    return shift * s / (1.0 + (shift - 1.0) * s)


def sample_video_sigma(rng: jax.Array, batch: int, shift: float = 5.0, num_train_timesteps: int = 1000) -> jax.Array:
    """Cosmos shifted logit-normal ``sigma [B]`` in ``[~0.005, 1]``."""
    u = jax.nn.sigmoid(jax.random.normal(rng, (batch,), F32))
    return shifted_sigma(u, shift, num_train_timesteps)


def beta_to_tau(u: jax.Array, s: float = 0.999) -> jax.Array:
    """GR00T's Beta draw ``u`` (mass near 1) -> our ``tau = 1 - s (1 - u)`` (mass near noise)."""
    return 1.0 - s * (1.0 - jnp.asarray(u, F32))


def sample_action_tau(rng: jax.Array, batch: int, alpha: float = 1.5, beta: float = 1.0, s: float = 0.999):
    """``tau [B]`` for the action flow: high-noise-weighted, in ``[1 - s, 1]``."""
    return beta_to_tau(jax.random.beta(rng, alpha, beta, (batch,), F32), s)


def tau_bucket(tau: jax.Array, num_buckets: int = 1000) -> jax.Array:
    """Integer noise bucket ``min(floor(tau * num_buckets), num_buckets - 1)`` (int32)."""
    return jnp.clip(jnp.floor(jnp.asarray(tau, F32) * num_buckets), 0, num_buckets - 1).astype(jnp.int32)


def euler_taus(num_steps: int) -> jax.Array:
    """The ``num_steps`` noise levels visited from noise: ``1 - k / num_steps``, k = 0..num_steps-1."""
    return 1.0 - jnp.arange(num_steps, dtype=F32) / num_steps


def euler_sample(velocity_fn: Callable[[jax.Array, jax.Array], jax.Array], noise: jax.Array, num_steps: int):
    """Integrate ``dx/dtau = v(x, tau)`` from ``tau = 1`` (``noise``) to ``tau = 0`` with ``num_steps``
    forward-Euler steps; ``velocity_fn(x, tau[B])``. Runs as a ``lax.fori_loop`` (jittable)."""
    batch = noise.shape[0]
    dt = 1.0 / num_steps

    def step(k, x):
        tau = jnp.full((batch,), 1.0 - k * dt, F32)
        return x - dt * velocity_fn(x, tau).astype(F32)

    return jax.lax.fori_loop(0, num_steps, step, noise.astype(F32))
