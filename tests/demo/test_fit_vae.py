"""The toy world's VAE fit: the latent standardisation is exact, a fit writes weights ``init.vae`` loads, and the
shipped fitted VAE (the demo's default) keeps the scene that a random one discards."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.convert.export import export_vae
from agra_jax.demo import MICRO_VAE
from agra_jax.demo.fit_vae import FOREGROUND, expert_clips, fit, standardize
from agra_jax.models import vae as vae_lib
from agra_jax.toyworld.env import ToyWorldEnv
from agra_jax.training.frozen import vae_params
from tests.helpers import rel_err, vae_init_config


@pytest.mark.slow
def test_fit_standardize_and_load(tmp_path):
    cfg = vae_lib.vae_config("micro")
    episodes = expert_clips(2, seed=3, height=32, width=48)
    assert all(f.shape[1:] == (32, 48, 3) and m.shape == f.shape[:3] and m.any() for f, m in episodes)
    params, history = fit(cfg, episodes, steps=2, batch=2, clip_frames=1, crop=(16, 16))
    assert len(history) == 2 and np.all(np.isfinite(history))

    clips = np.stack([f[:3] for f, _ in episodes]).reshape(-1, 1, 32, 48, 3)  # 6 single-frame clips
    std = standardize(cfg, jax.device_get(params), clips)
    vae = vae_lib.WanVAE(cfg.replace(dtype="float32", param_dtype="float32"))
    x = jnp.asarray(clips, jnp.float32) / 127.5 - 1.0
    reconstruct = jax.jit(lambda p: vae.apply({"params": p}, x))
    assert rel_err(reconstruct(std), reconstruct(params)) <= 1e-5
    encode = jax.jit(lambda p: vae.apply({"params": p}, x, method="encode"))
    z = np.asarray(vae_lib.normalize(encode(std))).reshape(-1, cfg.z_dim)
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-4)
    np.testing.assert_allclose(z.std(0), 1.0, rtol=1e-3)

    export_vae(std, cfg.replace(dtype="float32", param_dtype="float32"), str(tmp_path / "vae"))
    loaded = vae_params(vae_init_config(str(tmp_path / "vae")), cfg)
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(std)
    np.testing.assert_array_equal(loaded["quant_conv"]["kernel"], std["quant_conv"]["kernel"])


def test_shipped_micro_vae_keeps_the_scene():
    """On held-out scenes (evaluation seed, not the fit's) the shipped VAE's normalised latents have unit-scale
    statistics and it reconstructs the robot/boxes/objects far better than the random VAE the demo used before."""
    with open(os.path.join(MICRO_VAE, "fit.json")) as fh:
        assert json.load(fh)["args"]["steps"] > 0
    cfg = vae_lib.vae_config("micro", dtype="float32", param_dtype="float32")
    fitted = vae_params(vae_init_config(MICRO_VAE), cfg)
    random = vae_params(vae_init_config(""), cfg)
    env = ToyWorldEnv("id", seed=1000)
    first = [env.reset(ep) for ep in range(6)]  # 6 scenes, one frame each
    frames = np.stack([obs["image"] for obs in first])
    masks = FOREGROUND[np.stack([obs["class_map"] for obs in first])]
    x = jnp.asarray(frames[:, None], jnp.float32) / 127.5 - 1.0
    vae = vae_lib.WanVAE(cfg)
    encode = jax.jit(lambda p: vae_lib.normalize(vae.apply({"params": p}, x, method="encode")))
    z = np.asarray(encode(fitted)).reshape(-1, cfg.z_dim)
    assert np.all(np.abs(z.mean(0)) < 0.6) and np.all((z.std(0) > 0.4) & (z.std(0) < 2.5)), (z.mean(0), z.std(0))
    reconstruct = jax.jit(lambda p: vae.apply({"params": p}, x))

    def foreground_error(params):
        err = np.square(np.asarray(reconstruct(params))[:, 0] - np.asarray(x)[:, 0]).mean(-1)
        return float(err[masks].mean())

    fitted_err, random_err = foreground_error(fitted), foreground_error(random)
    assert fitted_err < 0.25 * random_err, (fitted_err, random_err)
