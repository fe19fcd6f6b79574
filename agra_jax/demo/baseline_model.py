"""The pixel baseline's network: a small FiLM ResNet (patchify stem; XLA:CPU convolutions are
slow, so the stages are few) on the current frame, conditioned on the instruction, with
spatial-softmax keypoints and an action-chunk head (flow matching, as Diffusion Policy's denoiser, or direct
regression).

Inputs: ``image`` uint8 ``[B, H, W, 3]``, ``state`` float32 ``[B, Ds]`` (normalised), ``text`` float32
``[B, L, D]`` (hashed instruction rows, ``agra_jax.data.hashed_text``). The encoder
(:meth:`BaselineNet.encode`) gives ``z [B, width]``: the instruction (flattened ``L x D``, so word order counts)
-> an MLP -> FiLM (per-channel scale and shift) after every residual block's normalisation, as in FiLM-conditioned
BC policies (BC-Z, RT-1); the last feature map -> one spatial-softmax keypoint ``(x, y)`` per channel (the
expected position of each feature, Levine et al. 2016, used by Diffusion Policy's image encoder), concatenated
with the state and the instruction embedding -> an MLP. The head (:meth:`BaselineNet.head`) maps ``z``,
a noisy chunk ``x_tau [B, K, Da]`` and ``tau [B]`` to the flow velocity ``[B, K, Da]`` (``head="flow"``), or
``z`` alone to the chunk (``head="regression"``; ``x_tau`` and ``tau`` are ignored).
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp

HEADS = ("flow", "regression")


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    stem: int = 4  # patchify stem: a stem x stem convolution at stride stem (64x96 -> 16x24)
    widths: tuple[int, ...] = (32, 64)  # residual stages; every stage after the first halves the map (-> 8x12)
    width: int = 256  # observation embedding and head MLP width
    head: str = "flow"
    action_horizon: int = 16
    action_dim: int = 3

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head: one of {HEADS}, got {self.head!r}")


def film(x: jax.Array, cond: jax.Array) -> jax.Array:
    """``x [B, H, W, C] * (1 + gamma) + beta`` with ``gamma, beta [B, C]`` from ``cond`` (zero-initialised:
    the block starts unconditioned)."""
    gb = nn.Dense(2 * x.shape[-1], kernel_init=nn.initializers.zeros)(cond)
    gamma, beta = jnp.split(gb, 2, axis=-1)
    return x * (1.0 + gamma[:, None, None, :]) + beta[:, None, None, :]


class FiLMBlock(nn.Module):
    width: int
    stride: int

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        groups = min(8, self.width // 4)
        y = nn.Conv(self.width, (3, 3), (self.stride, self.stride))(x)
        y = nn.relu(film(nn.GroupNorm(groups)(y), cond))
        y = nn.GroupNorm(groups)(nn.Conv(self.width, (3, 3))(y))
        if self.stride != 1 or x.shape[-1] != self.width:
            x = nn.Conv(self.width, (1, 1), (self.stride, self.stride))(x)
        return nn.relu(x + y)


def spatial_softmax(features: jax.Array) -> jax.Array:
    """``[B, H, W, C]`` -> ``[B, 2C]``: per channel the softmax-weighted mean ``(x, y)`` in ``[-1, 1]``."""
    _, h, w, c = features.shape
    weights = jax.nn.softmax(features.reshape(-1, h * w, c), axis=1)
    ys, xs = jnp.meshgrid(jnp.linspace(-1.0, 1.0, h), jnp.linspace(-1.0, 1.0, w), indexing="ij")
    grid = jnp.stack([xs.reshape(-1), ys.reshape(-1)], axis=-1)  # [H W, 2]
    return jnp.einsum("bnc,nd->bcd", weights, grid).reshape(-1, 2 * c)


def time_embedding(tau: jax.Array, dim: int = 64) -> jax.Array:
    """Sinusoidal code of ``tau [B]`` in ``[0, 1]`` -> ``[B, dim]``."""
    freqs = jnp.exp(jnp.linspace(0.0, jnp.log(1000.0), dim // 2))
    angles = tau[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def mlp(x: jax.Array, width: int, out: int, layers: int = 2) -> jax.Array:
    for _ in range(layers):
        x = nn.gelu(nn.Dense(width)(x))
    return nn.Dense(out)(x)


class BaselineNet(nn.Module):
    cfg: BaselineConfig

    def setup(self):
        self.encoder = _Encoder(self.cfg)
        self.velocity = _Head(self.cfg)

    def encode(self, image: jax.Array, state: jax.Array, text: jax.Array) -> jax.Array:
        return self.encoder(image, state, text)

    def head(self, z: jax.Array, x_tau: jax.Array, tau: jax.Array) -> jax.Array:
        return self.velocity(z, x_tau, tau)

    def __call__(self, image, state, text, x_tau, tau):
        return self.head(self.encode(image, state, text), x_tau, tau)


class _Encoder(nn.Module):
    cfg: BaselineConfig

    @nn.compact
    def __call__(self, image: jax.Array, state: jax.Array, text: jax.Array) -> jax.Array:
        c = self.cfg
        t = mlp(text.reshape(text.shape[0], -1), c.width, c.width // 2, layers=1)
        x = image.astype(jnp.float32) / 127.5 - 1.0
        x = nn.relu(nn.Conv(c.widths[0], (c.stem, c.stem), (c.stem, c.stem))(x))
        for i, width in enumerate(c.widths):
            x = FiLMBlock(width, 1 if i == 0 else 2)(x, t)
        keypoints = spatial_softmax(nn.Conv(c.widths[-1], (1, 1))(x))
        return mlp(jnp.concatenate([keypoints, state, t], axis=-1), c.width, c.width)


class _Head(nn.Module):
    cfg: BaselineConfig

    @nn.compact
    def __call__(self, z: jax.Array, x_tau: jax.Array, tau: jax.Array) -> jax.Array:
        c = self.cfg
        b = z.shape[0]
        inputs = [nn.gelu(z)]
        if c.head == "flow":
            inputs += [x_tau.reshape(b, -1), time_embedding(tau)]
        out = mlp(jnp.concatenate(inputs, axis=-1), 2 * c.width, c.action_horizon * c.action_dim, layers=3)
        return out.reshape(b, c.action_horizon, c.action_dim)
