"""Inference latency of ``agra_jax.models.wam.sample_actions``: one video-DiT pass at sigma = 1 from
the observation, the bridge and cross-attention K/V once, then ``num_inference_steps`` (4) Euler
steps of the action DiT.

Two figures per batch size, both AOT-compiled first, warm-up excluded, median of ``iters``:
``model``: from precomputed observation latents and text rows (what ``sample_actions`` takes);
``with_vae``: plus the frozen VAE encoding of the one observation frame, as
``agra_jax.policy.Policy`` runs it (image uint8 -> actions). Random weights (latency does not
depend on the values); the config's dtypes and attention implementation.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.bench.common import time_calls


def bench_infer(
    config,
    *,
    batch_sizes=(1, 8),
    warmup: int = 1,
    iters: int = 10,
    seed: int = 0,
    compile_options: dict | None = None,
) -> list[dict[str, Any]]:
    """``[{"batch_size", "model": timing, "with_vae": timing, "chunks_per_s"}]`` (timings in seconds).

    ``compile_options`` go to XLA (tests pass fast ones).
    """
    from agra_jax.config.typed import wam_config_from
    from agra_jax.models import vae as vae_lib
    from agra_jax.models.wam import init_wam, sample_actions

    cfg = wam_config_from(config)
    vae_cfg = vae_lib.vae_config(config.vae.preset, param_dtype=config.vae.dtype, dtype=config.vae.dtype)
    h, w = config.data.image_size
    t, lh, lw = vae_cfg.latent_shape((1, config.data.num_frames, h, w, 3))[1:4]
    _, params = init_wam(cfg, jax.random.PRNGKey(seed))
    vae = vae_lib.WanVAE(vae_cfg)
    vae_params = nn.meta.unbox(vae_lib.init_vae(vae_cfg, jax.random.PRNGKey(seed + 1))[1])
    v, a = cfg.video, cfg.action
    n_cond = cfg.num_condition_frames
    text_w = v.text_in_dim if v.use_crossattn_projection else v.text_dim

    def model_fn(p, obs_latents, text, state, emb, action_noise, video_noise):
        return sample_actions(cfg, p, obs_latents, text, state, emb, action_noise=action_noise, video_noise=video_noise)

    def policy_fn(p, vp, image, text, state, emb, action_noise, video_noise):
        pixels = vae_lib.pixels_to_unit(image[:, None])
        latents = vae_lib.normalize(vae.apply(vp, pixels, method="encode"))
        return model_fn(p, latents, text, state, emb, action_noise, video_noise)

    model_jit, policy_jit = jax.jit(model_fn), jax.jit(policy_fn)
    rows = []
    for b in batch_sizes:
        g = np.random.default_rng(seed + b)
        obs = jnp.asarray(g.standard_normal((b, n_cond, lh, lw, v.latent_channels)), jnp.float32)
        text = jnp.asarray(g.standard_normal((b, config.text.max_tokens, text_w)), jnp.float32)
        state = jnp.asarray(g.standard_normal((b, a.max_state_dim)), jnp.float32)
        emb = jnp.zeros((b,), jnp.int32)
        action_noise = jnp.asarray(g.standard_normal((b, a.action_horizon, a.max_action_dim)), jnp.float32)
        video_noise = jnp.asarray(g.standard_normal((b, t - n_cond, lh, lw, v.latent_channels)), jnp.float32)
        image = jnp.asarray(g.integers(0, 256, (b, h, w, 3), dtype=np.uint8))
        inputs = (obs, text, state, emb, action_noise, video_noise)
        model_args = (params, *inputs)
        full_args = (params, vae_params, image, *inputs[1:])
        model_fn_c = model_jit.lower(*model_args).compile(compile_options)
        full_fn_c = policy_jit.lower(*full_args).compile(compile_options)
        model = time_calls(_runner(model_fn_c, *model_args), warmup=warmup, iters=iters)
        full = time_calls(_runner(full_fn_c, *full_args), warmup=warmup, iters=iters)
        rows.append({"batch_size": b, "model": model, "with_vae": full, "chunks_per_s": b / full["median_s"]})
    return rows


def _runner(fn, *args):
    return lambda: fn(*args).block_until_ready()


def format_infer(rows: list[dict], config) -> str:
    out = [f"sample_actions ({config.name}, {jax.default_backend()}: {jax.devices()[0].device_kind}), median latency"]
    for r in rows:
        out.append(
            f"batch {r['batch_size']}: {r['model']['median_s'] * 1e3:.1f} ms from latents, "
            f"{r['with_vae']['median_s'] * 1e3:.1f} ms from the image (VAE encode included); "
            f"{r['chunks_per_s']:.2f} chunks/s"
        )
    return "\n".join(out)
