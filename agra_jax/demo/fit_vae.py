"""Fit the ``micro`` Wan VAE to toy-world clips, so the demo starts from a trained VAE as a real run starts
from NVIDIA's (no VAE weights can be downloaded here, and a randomly initialised one discards most of the
scene: a linear probe finds the objects' tokens in 14-18 % of held-out scenes from its latents, 52 % from
the pixels).

    python -m agra_jax.demo.fit_vae --out=agra_jax/demo/assets/micro_vae --steps=2400

Training clips: expert rollouts of the ``id`` split (TRAIN textures only, data seed ``--seed``, which the
evaluation never uses), ``--frames`` consecutive frames at random crops of ``--crop`` pixels (the VAE is
convolutional). Loss: per-pixel squared error of the reconstruction, weighted ``1 + object_weight`` on the
pixels of the robot, boxes and objects (the renderer's class map), so the 16-channel latents keep the small
objects rather than the table texture. Output: a diffusers ``AutoencoderKLWan`` directory (``config.json``
+ ``diffusion_pytorch_model.safetensors``, fp32; ``init.vae`` and diffusers both read it) and ``fit.json``
(the command's arguments and losses). The demo's default ``init.vae`` is the one shipped in
``agra_jax/demo/assets/micro_vae`` (:data:`MICRO_VAE`), written by the command above.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from agra_jax import cli
from agra_jax.convert.export import export_vae
from agra_jax.models import vae as vae_lib
from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.toyworld.expert import expert_episode
from agra_jax.toyworld.world import CLASSES

FOREGROUND = np.arange(len(CLASSES)) >= CLASSES.index("robot")  # by class id: robot, box, the shapes


def expert_clips(episodes: int, seed: int, height: int, width: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per expert episode ``(frames uint8 [T, H, W, 3], foreground bool [T, H, W])``."""
    env, out = ToyWorldEnv("id", seed, height, width), []
    for ep in range(episodes):
        observations, _, _ = expert_episode(env, ep, noise=0.1, seed=seed)
        out.append(
            (np.stack([o["image"] for o in observations]), FOREGROUND[np.stack([o["class_map"] for o in observations])])
        )
    return out


def fit(
    cfg: vae_lib.VAEConfig,
    episodes: list[tuple[np.ndarray, np.ndarray]],
    *,
    steps: int,
    batch: int = 8,
    clip_frames: int = 5,
    crop: tuple[int, int] = (32, 48),
    lr: float = 2e-3,
    object_weight: float = 9.0,
    seed: int = 0,
    log_every: int = 0,
) -> tuple[dict, list[float]]:
    """``(params, loss history)``: Adam on random ``clip_frames x crop`` windows of the ``episodes``
    (:func:`expert_clips`; those shorter than ``clip_frames`` are skipped)."""
    cfg = cfg.replace(dtype="float32", param_dtype="float32")
    vae = vae_lib.WanVAE(cfg)
    ch, cw = crop
    sc = cfg.spatial_compression
    episodes = [e for e in episodes if len(e[0]) >= clip_frames]
    if not episodes:
        raise ValueError(f"no episode has {clip_frames} frames")
    h, w = episodes[0][0].shape[1:3]
    if ch % sc or cw % sc or ch > h or cw > w:
        raise ValueError(f"crop {crop} must be multiples of {sc} within the frames {(h, w)}")
    params = nn.meta.unbox(vae_lib.init_vae(cfg, jax.random.PRNGKey(seed))[1])["params"]
    schedule = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, steps // 20), max(steps, 2), lr * 0.05)
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(schedule))
    opt = tx.init(params)

    @jax.jit
    def step(params, opt, clip, weight):
        def loss(p):
            err = jnp.square(vae.apply({"params": p}, clip) - clip).mean(-1)
            return jnp.sum(err * weight) / jnp.sum(weight)

        value, grads = jax.value_and_grad(loss)(params)
        updates, opt = tx.update(grads, opt, params)
        return optax.apply_updates(params, updates), opt, value

    rng, history, t0 = np.random.default_rng(seed), [], time.time()
    for k in range(steps):
        clips, weights = [], []
        for i in rng.integers(0, len(episodes), batch):
            frames, fg = episodes[i]
            s = rng.integers(0, len(frames) - clip_frames + 1)
            y, x = rng.integers(0, h - ch + 1), rng.integers(0, w - cw + 1)
            win = (slice(s, s + clip_frames), slice(y, y + ch), slice(x, x + cw))
            clips.append(vae_lib.pixels_to_unit(frames[win]))
            weights.append(1.0 + object_weight * fg[win])
        params, opt, value = step(
            params, opt, jnp.asarray(np.stack(clips)), jnp.asarray(np.stack(weights), jnp.float32)
        )
        history.append(float(value))
        if log_every and (k + 1) % log_every == 0:
            print(f"step {k + 1}: loss {np.mean(history[-log_every:]):.4f} ({time.time() - t0:.0f} s)", flush=True)
    return params, history


def standardize(cfg: vae_lib.VAEConfig, params: dict, clips: np.ndarray) -> dict:
    """Reparametrise ``quant_conv`` (the posterior mean's channels) and ``post_quant_conv`` so that
    ``normalize(encode(clips))`` has zero mean and unit std per channel, as the DiT expects of Wan latents,
    while ``decode(encode(x))`` is unchanged: ``z' = a z + d`` out, ``W_post' = W_post / a`` and
    ``b_post' = b_post - W_post' d`` in. ``clips`` uint8 ``[N, T, H, W, 3]``."""
    vae = vae_lib.WanVAE(cfg.replace(dtype="float32", param_dtype="float32"))
    x = vae_lib.pixels_to_unit(jnp.asarray(clips))
    z = np.asarray(jax.jit(lambda p, x: vae.apply({"params": p}, x, method="encode"))(params, x))
    z = z.reshape(-1, cfg.z_dim).astype(np.float64)
    mu, sd = z.mean(0), z.std(0) + 1e-6
    lm, ls = np.asarray(vae_lib.LATENTS_MEAN), np.asarray(vae_lib.LATENTS_STD)
    a, d = ls / sd, lm - ls * mu / sd  # (a z + d - lm) / ls = (z - mu) / sd
    q, post = dict(params["quant_conv"]), dict(params["post_quant_conv"])
    zc = cfg.z_dim
    q["kernel"] = np.asarray(q["kernel"]).copy()
    q["bias"] = np.asarray(q["bias"]).copy()
    q["kernel"][..., :zc] *= a
    q["bias"][:zc] = q["bias"][:zc] * a + d
    w = np.asarray(post["kernel"]) / a[:, None]  # [1, 1, 1, z (in), z (out)]
    post["bias"] = np.asarray(post["bias"]) - np.einsum("i,io->o", d, w[0, 0, 0])
    post["kernel"] = w
    cast = lambda t: jax.tree_util.tree_map(lambda v: np.asarray(v, np.float32), t)  # noqa: E731
    return {**params, "quant_conv": cast(q), "post_quant_conv": cast(post)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="diffusers AutoencoderKLWan directory to write")
    p.add_argument("--steps", type=int, default=2400)  # the shipped asset's
    p.add_argument("--episodes", type=int, default=64)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--preset", default="micro")
    args = p.parse_args(argv)
    t0 = time.time()
    episodes = expert_clips(args.episodes, args.seed, 64, 96)
    cfg = vae_lib.vae_config(args.preset, dtype="float32", param_dtype="float32")
    params, history = fit(cfg, episodes, steps=args.steps, batch=args.batch, seed=args.seed, log_every=100)
    rng = np.random.default_rng(args.seed)
    clips = np.stack([f[s : s + 5] for f, _ in episodes if len(f) >= 5 for s in rng.integers(0, len(f) - 4, 4)])
    params = standardize(cfg, jax.device_get(params), clips)
    export_vae(params, cfg, args.out)
    first, last = float(np.mean(history[:20])), float(np.mean(history[-20:]))
    with open(os.path.join(args.out, "fit.json"), "w") as fh:
        json.dump({"args": vars(args), "weighted_loss": [first, last], "seconds": time.time() - t0}, fh, indent=2)
    print(
        f"{args.preset} VAE, {args.steps} steps on {len(episodes)} episodes: weighted loss "
        f"{first:.4f} -> {last:.4f} ({time.time() - t0:.0f} s) -> {args.out}"
    )


if __name__ == "__main__":
    cli.main(main)
