"""The toy world's VAE fit: the latent standardisation is exact, and a fit writes weights ``init.vae`` loads."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
from conftest import rel_err

from agra_jax.convert.jax_params import save_converted
from agra_jax.models import vae as vae_lib
from agra_jax.toyworld.fit_vae import expert_clips, fit, standardize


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

    from agra_jax.training.frozen import vae_params

    save_converted(str(tmp_path / "vae"), "wan_vae", cfg, std)
    config = ml_collections.ConfigDict({"init": {"vae": str(tmp_path / "vae")}, "vae": {"dtype": "float32"}})
    config.train = {"seed": 0}
    loaded = vae_params(config, cfg)
    assert jax.tree_util.tree_structure(loaded) == jax.tree_util.tree_structure(std)
    np.testing.assert_array_equal(loaded["quant_conv"]["kernel"], std["quant_conv"]["kernel"])
