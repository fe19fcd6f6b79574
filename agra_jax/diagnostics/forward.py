"""The policy's inference split into the stages the diagnostics look between (all jitted, fp32 noise explicit).

``observation -> encode -> video pass at sigma = 1 (taps) -> tokens [S, B, N, D] -> bridge -> action DiT``.
``N = T' gh gw`` tokens in row-major ``(t, i, j)`` order (``wam._stack_tokens``), ``S`` bridge source layers.
:meth:`Passes.head` runs the same Euler sampler as :func:`agra_jax.models.wam.sample_actions` and also
returns the action DiT's cross-attention averaged over heads, action tokens and Euler steps.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models import vae as vae_lib
from agra_jax.models.action_dit import ActionDiT
from agra_jax.models.bridge import Bridge
from agra_jax.models.video_dit import VideoDiT
from agra_jax.models.wam import _stack_tokens, condition_mask, frame_sigma, pad_to

F32 = jnp.float32


def _attention_leaf(intermediates) -> jax.Array:
    leaves = [v for p, v in jax.tree_util.tree_leaves_with_path(intermediates) if "attn2" in jax.tree_util.keystr(p)]
    if len(leaves) != 1:
        raise RuntimeError(f"expected one sown cross-attention array, found {len(leaves)}")
    return leaves[0]  # [N_blocks, B, H, Nq, Nv]


class Passes:
    """Jitted stages over one :class:`agra_jax.policy.Policy` (see the module docstring)."""

    def __init__(self, policy):
        self.policy, self.cfg = policy, policy.cfg
        t, h, w = policy.latent_grid
        p = self.cfg.video.patch_size
        self.token_grid = (t // p[0], h // p[1], w // p[2])  # (T', gh, gw)
        self.vae = vae_lib.WanVAE(policy.vae_cfg)

    # ---------------------------------------------------------------- inputs
    def inputs(self, obs: dict) -> dict:
        """Validated model inputs of a policy observation plus its text rows (``Policy`` conventions)."""
        x = self.policy.normalized_inputs(obs)
        x["text"] = self.policy.text_rows(obs)
        return x

    @functools.cached_property
    def _encode(self):
        def run(vae_params, video):
            pixels = vae_lib.pixels_to_unit(video)
            return vae_lib.normalize(self.vae.apply({"params": vae_params}, pixels, method="encode"))

        return jax.jit(run)

    def encode(self, image) -> jax.Array:
        """uint8 ``[B, H, W, 3]`` -> normalised observation latents ``[B, 1, h, w, C]``; a clip
        ``[B, 1 + 4k, H, W, 3]`` -> ``[B, 1 + k, h, w, C]``."""
        image = jnp.asarray(image)
        return self._encode(self.policy.vae_params, image[:, None] if image.ndim == 4 else image)

    @functools.cached_property
    def _decode(self):
        def run(vae_params, latents):
            video = self.vae.apply({"params": vae_params}, vae_lib.denormalize(latents), method="decode")
            return vae_lib.unit_to_pixels(video)

        return jax.jit(run)

    def decode(self, latents) -> np.ndarray:
        """Normalised latents ``[B, T', h, w, C]`` -> uint8 video ``[B, 1 + 4 (T' - 1), H, W, 3]``."""
        return np.asarray(self._decode(self.policy.vae_params, jnp.asarray(latents, F32)))

    # ---------------------------------------------------------------- video DiT
    @functools.partial(jax.jit, static_argnums=(0, 5))
    def _video(self, params, latents, sigma, text, taps):
        cfg = self.cfg
        b, t = latents.shape[:2]
        cond = condition_mask(cfg, b, t)
        out = VideoDiT(cfg.video).apply(
            {"params": params}, latents, frame_sigma(cfg, sigma, cond), text, condition_mask=cond, taps=taps
        )
        return out if taps else (out, {})

    def video(self, latents, sigma, text, taps=()) -> tuple[jax.Array, dict[int, jax.Array]]:
        """Velocity ``[B, T', h, w, C]`` and tapped hidden states ``{layer: [B, T', gh, gw, D]}``;
        ``latents`` holds the clean condition frames and the noisy future, ``sigma [B]`` the future's level."""
        taps = tuple(sorted(set(int(i) for i in taps)))
        return self._video(self.policy.params["video_dit"], latents, jnp.asarray(sigma, F32), text, taps)

    def tokens(self, obs_latents, video_noise, text, extra_taps=()) -> tuple[jax.Array, dict[int, jax.Array]]:
        """The action-conditioning pass at sigma = 1: bridge input ``[S, B, N, D]`` and all tapped layers."""
        latents = jnp.concatenate([jnp.asarray(obs_latents, F32), jnp.asarray(video_noise, F32)], axis=1)
        taps = set(self.cfg.bridge_sources) | set(extra_taps)
        _, hidden = self.video(latents, jnp.ones((latents.shape[0],), F32), text, taps)
        return _stack_tokens(hidden, self.cfg.bridge_sources), hidden

    # ---------------------------------------------------------------- bridge + action DiT
    @functools.partial(jax.jit, static_argnums=0)
    def _head(self, params, tokens, state, embodiment_id, action_noise):
        cfg, a = self.cfg, self.cfg.action
        guidance = Bridge(cfg.bridge, a.num_blocks).apply({"params": params["bridge"]}, tokens)
        dit = ActionDiT(a)
        kv = dit.apply({"params": params["action_dit"]}, guidance, method="guidance_kv")
        state = pad_to(state.astype(F32), a.max_state_dim, "state")
        b, k = action_noise.shape[:2]
        steps = cfg.num_inference_steps
        dt = 1.0 / steps

        def body(i, carry):
            x, att = carry
            tau = jnp.full((b,), 1.0 - i * dt, F32)
            v, inter = dit.apply(
                {"params": params["action_dit"]},
                kv,
                state,
                x,
                tau,
                embodiment_id,
                method="velocity",
                mutable=["intermediates"],
            )
            probs = _attention_leaf(inter)[..., -k:, :]  # action-token queries
            return x - dt * v.astype(F32), att + probs.mean(axis=(2, 3)) / steps

        att0 = jnp.zeros((a.num_blocks, b, tokens.shape[2]), F32)
        return jax.lax.fori_loop(0, steps, body, (action_noise.astype(F32), att0))

    def head(self, tokens, state, embodiment_id, action_noise) -> tuple[jax.Array, jax.Array]:
        """Normalised actions ``[B, K, max_action_dim]`` and cross-attention ``[num_blocks, B, N]`` (each row
        a distribution over the ``N`` video tokens), from the bridge input ``tokens [S, B, N, D]``."""
        return self._head(
            self.policy.params,
            jnp.asarray(tokens, F32),
            jnp.asarray(state, F32),
            jnp.asarray(embodiment_id, jnp.int32),
            jnp.asarray(action_noise, F32),
        )

    def noise(self, batch: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Seeded ``(action_noise, video_noise)`` in the policy's shapes."""
        g = np.random.default_rng(seed)
        p = self.policy
        return (
            g.standard_normal(p.action_noise_shape(batch)).astype(np.float32),
            g.standard_normal(p.video_noise_shape(batch)).astype(np.float32),
        )
