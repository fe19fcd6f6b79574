"""VAE encode throughput (wraps :func:`agra_jax.bench_vae.bench_vae_encode`)."""

from __future__ import annotations

from typing import Any

from agra_jax.bench_vae import bench_vae_encode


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
