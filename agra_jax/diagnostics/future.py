"""``analyze future``: the video DiT's predicted future, decoded by the VAE (what the world model imagines).

From the observation latent (clean condition frame) and seeded noise on the future frames:

* **one step** at sigma = 1: ``x0 = eps - v(eps, 1)`` (the velocity predicts ``eps - x0``) -- exactly what
  the action head's conditioning pass sees as its prediction;
* **multi-step**: ``steps`` Euler steps of the rectified flow over the shifted schedule
  ``sigma = shift u / (1 + (shift - 1) u)``, ``u = 1 .. 0`` (``shift``: the training ``video_shift``).

Writes ``future.png`` (per sample rows: ground truth, VAE reconstruction, one step, multi-step; columns:
pixel frames), ``future.mp4`` (the rows side by side) and ``future.json`` (latent MSE against the encoded
ground-truth clip and pixel PSNR on the future frames).
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from agra_jax.diagnostics.data import Sample, batch_observation
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import save_grid, save_mp4, write_json

F32 = jnp.float32


def schedule(steps: int, shift: float) -> np.ndarray:
    """``steps + 1`` noise levels from 1 down to 0 (shifted toward high noise for ``shift > 1``)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    u = np.linspace(1.0, 0.0, steps + 1)
    return shift * u / (1.0 + (shift - 1.0) * u)


def predict(passes: Passes, obs_latents, text, noise, sigmas: np.ndarray) -> jnp.ndarray:
    """Euler integration of the future latents over ``sigmas`` (condition frames kept clean)."""
    n = obs_latents.shape[1]
    x = jnp.asarray(noise, F32)
    for s0, s1 in zip(sigmas[:-1], sigmas[1:], strict=True):
        latents = jnp.concatenate([obs_latents, x], axis=1)
        v, _ = passes.video(latents, jnp.full((x.shape[0],), s0, F32), text)
        x = x + (s1 - s0) * v[:, n:]
    return jnp.concatenate([obs_latents, x], axis=1)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


def run(
    passes: Passes, samples: list[Sample], out_dir: str, *, seed: int = 0, steps: int = 8, shift: float | None = None
) -> dict:
    shift = passes.cfg.video_shift if shift is None else float(shift)
    x = passes.inputs(batch_observation(samples))
    _, noise = passes.noise(len(samples), seed)
    obs = passes.encode(x["image"])
    clip = np.stack([s.clip for s in samples])
    truth = passes.encode(clip)
    one = predict(passes, obs, x["text"], noise, np.asarray([1.0, 0.0]))
    multi = predict(passes, obs, x["text"], noise, schedule(steps, shift))
    n = passes.cfg.num_condition_frames
    videos = {"ground truth": clip, "vae recon": passes.decode(truth), "one step": passes.decode(one)}
    videos[f"{steps} steps"] = passes.decode(multi)
    frames = min(v.shape[1] for v in videos.values())
    rows, titles = [], []
    for b, s in enumerate(samples):
        for name, v in videos.items():
            rows.append(list(v[b, :frames]))
            titles.append(f"ep {s.episode_index} t={s.frame_index} {name}")
    png = save_grid(os.path.join(out_dir, "future.png"), rows, [f"f{i}" for i in range(frames)], titles, scale=1)
    movie = np.concatenate(
        [np.concatenate([v[b, :frames] for v in videos.values()], axis=2) for b in range(len(samples))], axis=1
    )
    mp4 = save_mp4(os.path.join(out_dir, "future.mp4"), movie)
    fut = slice(n, None)
    first_future_px = 1 + 4 * (n - 1)
    report = {
        "command": "future",
        "seed": seed,
        "steps": steps,
        "shift": shift,
        "latent_mse": {
            "one_step": float(jnp.mean((one[:, fut] - truth[:, fut]) ** 2)),
            "multi_step": float(jnp.mean((multi[:, fut] - truth[:, fut]) ** 2)),
            "noise": float(jnp.mean((jnp.asarray(noise) - truth[:, fut]) ** 2)),
        },
        "pixel_psnr_future": {
            name: psnr(v[:, first_future_px:frames], clip[:, first_future_px:frames])
            for name, v in videos.items()
            if name != "ground truth"
        },
        "rows": list(videos),
        "png": str(png),
        "mp4": str(mp4),
    }
    write_json(os.path.join(out_dir, "future.json"), report)
    return report
