"""VAE encode throughput (random weights; throughput does not depend on the values).

``bench_vae_encode()`` jit-compiles ``WanVAE.encode`` for one clip (default: the full-size ``wan2.1``
config, 17 x 192 x 336, the training clip) on the default backend, runs ``warmup`` untimed and
``iters`` timed calls, and returns clips per second; ``bench_vae(config)`` runs it on a config's clip
(``python -m agra_jax.bench vae``).
"""

from __future__ import annotations

import time
from typing import Any

import jax
import jax.numpy as jnp

from agra_jax.models.vae import init_vae, vae_config


def bench_vae_encode(
    preset: str = "wan2.1",
    *,
    frames: int = 17,
    height: int = 192,
    width: int = 336,
    batch: int = 1,
    dtype: str = "float32",
    param_dtype: str | None = None,
    warmup: int = 1,
    iters: int = 2,
) -> float:
    """Clips/s of ``encode`` on ``[batch, frames, height, width, 3]``.

    ``dtype`` is the compute dtype (fp32 by default: XLA:CPU has no fast bf16 convolutions; pass
    ``"bfloat16"`` on GPU/TPU). ``param_dtype`` defaults to ``dtype``.
    """
    cfg = vae_config(preset, dtype=dtype, param_dtype=param_dtype or dtype)
    cfg.latent_shape((batch, frames, height, width, 3))  # fail fast on a bad clip size
    model, variables = init_vae(cfg, jax.random.PRNGKey(0))
    encode = jax.jit(lambda v, x: model.apply(v, x, method="encode"))
    video = jax.random.uniform(jax.random.PRNGKey(1), (batch, frames, height, width, 3), jnp.float32, -1.0, 1.0)
    for _ in range(max(warmup, 1)):  # the first call compiles
        encode(variables, video).block_until_ready()
    start = time.perf_counter()
    for _ in range(iters):
        encode(variables, video).block_until_ready()
    return batch * iters / (time.perf_counter() - start)


def bench_vae(config=None, *, batch: int = 1, iters: int = 2, dtype: str | None = None) -> dict[str, Any]:
    """Clips/s of the config's VAE on its training clip (default: Wan2.1, 17 x 192 x 336, fp32)."""
    preset, frames, size, dt = "wan2.1", 17, (192, 336), "float32"
    if config is not None:
        preset, frames, size = config.vae.preset, config.data.num_frames, tuple(config.data.image_size)
        dt = config.vae.dtype
    dt = dtype or dt
    rate = bench_vae_encode(preset, frames=frames, height=size[0], width=size[1], batch=batch, dtype=dt, iters=iters)
    return {"preset": preset, "clip": (frames, *size), "batch": batch, "dtype": dt, "clips_per_s": rate}


def format_vae(r: dict) -> str:
    return (
        f"VAE {r['preset']} encode, clip {r['clip']}, batch {r['batch']}, {r['dtype']}: {r['clips_per_s']:.3f} clips/s"
    )
