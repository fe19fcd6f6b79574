"""The world action model: video DiT -> bridge -> action DiT, AGRA projector, the training loss and
the action sampler. Pure functions over an explicit parameter dict
``{"video_dit", "bridge", "action_dit", "agra_projector" (only with AGRA)}``.

Training (:func:`compute_loss`), ``batch``::

    latents       [B, T, h, w, C]   normalised VAE latents; frames [0, n_cond) are the observation
    text          [B, L, Dtxt]      text embedding (VideoDiTConfig.text_in_dim)
    agra_target   [B, T, h/2, w/2, Dd]  frozen target-encoder features on the token grid (AGRA only)
    state         [B, Ds]   state_mask [B, Ds]      (Ds <= max_state_dim, zero-padded here)
    actions       [B, K, Da]   action_mask [B, K, Da]  (Da <= max_action_dim, zero-padded here)
    embodiment_id int32 [B]

1. video pass at sigma ~ shifted logit-normal, condition frames clean (mask 1) -> L_vid;
2. action-conditioning pass at sigma = 1 (future frames = fresh noise, condition frames clean)
   -> taps -> bridge -> action DiT at tau ~ Beta (high noise) -> L_act (masked MSE);
   ``head_pass="video"`` (SharedDenoisingPass) feeds the head from pass 1 instead and skips pass 2;
3. AGRA: projector on ``agra_layers`` of ``aligned_pass`` vs stop_gradient(target) -> L_agra.

``L = lambda_video L_vid + lambda_action L_act + lambda_agra L_agra``; with ``freeze_backbone`` the
video-DiT parameters sit behind ``stop_gradient`` so every term leaves them untouched.

Inference (:func:`sample_actions`): one video pass at sigma = 1 from the observation, bridge and the
cross-attention K/V once, ``num_inference_steps`` Euler steps of the action DiT from noise. The
returned actions are normalised; the caller un-normalises them with the dataset statistics.
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from agra_jax.models import flow, losses
from agra_jax.models.action_dit import ActionDiT
from agra_jax.models.bridge import Bridge
from agra_jax.models.projector import AGRAProjector
from agra_jax.models.video_dit import VideoDiT
from agra_jax.models.wam_config import WAMConfig

F32 = jnp.float32
NOISE_KEYS = ("video_sigma", "video_eps", "cond_eps", "text_keep", "action_tau", "action_eps")


class WorldActionModel(nn.Module):
    """Container whose ``init`` creates the parameter dict; the passes are pure functions below."""

    cfg: WAMConfig

    def setup(self):
        cfg = self.cfg.validate()
        self.video_dit = VideoDiT(cfg.video)
        self.bridge = Bridge(cfg.bridge, cfg.action.num_blocks)
        self.action_dit = ActionDiT(cfg.action)
        if cfg.agra:
            self.agra_projector = AGRAProjector(len(cfg.agra_layers), cfg.projector_dim, cfg.target_dim)

    def __call__(self, latents, text, state, noisy_actions, tau, embodiment_id):
        cfg = self.cfg
        taps = sorted(set(cfg.bridge_sources) | set(cfg.agra_layers if cfg.agra else ()))
        b = latents.shape[0]
        _, hidden = self.video_dit(latents, jnp.ones((b,)), text, taps=taps)
        guidance = self.bridge(_stack_tokens(hidden, cfg.bridge_sources))
        velocity = self.action_dit(guidance, state, noisy_actions, tau, embodiment_id)
        if cfg.agra:
            return velocity, self.agra_projector(_stack_grid(hidden, cfg.agra_layers))
        return velocity


def _stack_tokens(hidden: dict[int, jax.Array], layers) -> jax.Array:
    """``{layer: [B, T, h, w, D]}`` -> ``[len(layers), B, T*h*w, D]``."""
    return jnp.stack([hidden[i].reshape(hidden[i].shape[0], -1, hidden[i].shape[-1]) for i in layers])


def _stack_grid(hidden: dict[int, jax.Array], layers) -> jax.Array:
    return jnp.stack([hidden[i] for i in layers])


def pad_to(x: jax.Array, size: int, name: str) -> jax.Array:
    """Zero-pad the last axis of ``x`` to ``size`` (``name`` labels the error)."""
    if x.shape[-1] > size:
        raise ValueError(f"{name} has {x.shape[-1]} dims, more than the configured maximum {size}")
    return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, size - x.shape[-1])])


def init_wam(cfg: WAMConfig, rng: jax.Array, grid: tuple[int, int, int] = (2, 2, 2), text_len: int = 4):
    """``(model, params)`` with plain (unboxed) arrays; params don't depend on the dummy grid."""
    model = WorldActionModel(cfg.validate())
    shapes = _dummy_inputs(cfg, grid, text_len)
    variables = jax.jit(model.init)(rng, *shapes)
    return model, nn.meta.unbox(variables)["params"]


def abstract_params(cfg: WAMConfig) -> dict:
    """Parameter ``ShapeDtypeStruct`` tree via ``jax.eval_shape`` (no allocation)."""
    return jax.eval_shape(lambda: init_wam(cfg, jax.random.PRNGKey(0))[1])


def _dummy_inputs(cfg: WAMConfig, grid, text_len):
    v, a = cfg.video, cfg.action
    t, h, w = (g * p for g, p in zip(grid, v.patch_size, strict=True))
    text_w = v.text_in_dim if v.use_crossattn_projection else v.text_dim
    return (
        jnp.zeros((1, t, h, w, v.latent_channels)),
        jnp.zeros((1, text_len, text_w)),
        jnp.zeros((1, a.max_state_dim)),
        jnp.zeros((1, a.action_horizon, a.max_action_dim)),
        jnp.ones((1,)),
        jnp.zeros((1,), jnp.int32),
    )


def draw_noise(cfg: WAMConfig, rng: jax.Array, batch: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """All random draws of one training step (keys :data:`NOISE_KEYS`), from one explicit key."""
    x0 = batch["latents"]
    b = x0.shape[0]
    n = b * cfg.action_noise_repeats  # action draws: repeat r of sample i at r * B + i
    k = batch["actions"].shape[1]
    keys = jax.random.split(rng, 6)
    return {
        "video_sigma": flow.sample_video_sigma(keys[0], b, cfg.video_shift, cfg.num_train_timesteps),
        "video_eps": jax.random.normal(keys[1], x0.shape, F32),
        "cond_eps": jax.random.normal(keys[2], x0.shape, F32),
        "text_keep": jax.random.bernoulli(keys[3], 1.0 - cfg.text_dropout, (b,)).astype(F32),
        "action_tau": flow.sample_action_tau(keys[4], n, *cfg.action_beta, cfg.action_noise_s),
        "action_eps": jax.random.normal(keys[5], (n, k, cfg.action.max_action_dim), F32),
    }


def condition_mask(cfg: WAMConfig, batch: int, frames: int) -> jax.Array:
    return (jnp.arange(frames) < cfg.num_condition_frames).astype(F32)[None].repeat(batch, 0)


def frame_sigma(cfg: WAMConfig, sigma: jax.Array, cond: jax.Array) -> jax.Array:
    """Per-frame ``sigma [B, T]``: the sampled one, or ``cond_frame_sigma`` on condition frames."""
    s = jnp.broadcast_to(jnp.asarray(sigma, F32)[:, None], cond.shape)
    return s if cfg.cond_frame_sigma is None else jnp.where(cond > 0, cfg.cond_frame_sigma, s)


def _cfg(model_or_cfg) -> WAMConfig:
    return model_or_cfg.cfg if isinstance(model_or_cfg, WorldActionModel) else model_or_cfg


def compute_loss(
    model_or_cfg: WorldActionModel | WAMConfig,
    params: dict[str, Any],
    batch: dict[str, jax.Array],
    rng: jax.Array,
    noise: dict[str, jax.Array] | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Total loss and metrics ``{"loss_video", "loss_action", "loss_agra" (AGRA on), "loss"}``; with
    ``lambda_action = 0`` the head is not run and ``loss_action`` is absent.

    ``noise`` overrides any of the draws of :func:`draw_noise` (for parity tests); the rest come from
    ``rng``. Jittable (``cfg`` static).
    """
    cfg = _cfg(model_or_cfg).validate()
    drawn = draw_noise(cfg, rng, batch)
    if noise:
        unknown = set(noise) - set(NOISE_KEYS)
        if unknown:
            raise ValueError(f"noise has unknown keys {sorted(unknown)}; expected a subset of {NOISE_KEYS}")
        drawn.update(noise)
    noise = drawn
    video = VideoDiT(cfg.video)
    vparams = params["video_dit"]
    if cfg.freeze_backbone:
        vparams = jax.lax.stop_gradient(vparams)
    x0 = batch["latents"].astype(F32)
    b, t = x0.shape[:2]
    cond = condition_mask(cfg, b, t)
    condb = cond.astype(bool)[:, :, None, None, None]
    text = batch["text"]
    taps = cfg.pass_taps()
    hidden: dict[str, dict[int, jax.Array]] = {}
    metrics: dict[str, jax.Array] = {}
    total = jnp.zeros((), F32)

    # The passes share the video-DiT weights and no sample sees another, so they run as one call on
    # the interleaved batch (row ``n * i + slot`` = sample ``i`` of pass ``slot``: one compiled graph, larger
    # matmuls); each pass keeps its own inputs. Interleaving keeps a sample's passes on the device that
    # holds the sample: concatenating along the sharded batch axis cost all-to-alls and permutes per step.
    inputs: dict[str, tuple[jax.Array, jax.Array, jax.Array]] = {}
    if "video" in taps:
        sigma = noise["video_sigma"]
        x_t = jnp.where(condb, x0, flow.interpolate(x0, noise["video_eps"], sigma))
        inputs["video"] = (x_t, frame_sigma(cfg, sigma, cond), losses.drop_text(text, noise["text_keep"]))
    if "action_cond" in taps:
        x_c = jnp.where(condb, x0, noise["cond_eps"].astype(F32))  # sigma = 1: pure noise on future frames
        inputs["action_cond"] = (x_c, frame_sigma(cfg, jnp.ones((b,), F32), cond), text)
    names = list(inputs)
    all_taps = tuple(sorted(set().union(*(taps[n] for n in names))))
    n = len(names)

    def interleave(xs: list[jax.Array]) -> jax.Array:
        return jnp.stack(xs, axis=1).reshape((n * b, *xs[0].shape[1:]))

    def pass_rows(x: jax.Array, slot: int) -> jax.Array:
        return x.reshape((b, n, *x.shape[1:]))[:, slot]

    out = video.apply(
        {"params": vparams},
        *(interleave([inputs[name][i] for name in names]) for i in range(3)),
        condition_mask=jnp.repeat(cond, n, axis=0),
        taps=all_taps,
    )
    velocity, tapped = out if all_taps else (out, {})  # no taps (stage 1 without AGRA): the velocity alone
    for slot, name in enumerate(names):
        hidden[name] = {layer: pass_rows(tapped[layer], slot) for layer in taps[name]}
    if "video" in taps:
        velocity = pass_rows(velocity, names.index("video"))
        metrics["loss_video"] = losses.video_flow_loss(velocity, x0, noise["video_eps"], cond)
        total = total + cfg.lambda_video * metrics["loss_video"]

    if cfg.lambda_action > 0:
        metrics["loss_action"] = _action_loss(cfg, params, hidden[cfg.head_pass], batch, noise)
        total = total + cfg.lambda_action * metrics["loss_action"]

    if cfg.agra:
        if "agra_target" not in batch:
            raise ValueError("AGRA is on (WAMConfig.agra) but the batch has no 'agra_target'")
        projector = AGRAProjector(len(cfg.agra_layers), cfg.projector_dim, cfg.target_dim)
        z = projector.apply(
            {"params": params["agra_projector"]}, _stack_grid(hidden[cfg.aligned_pass], cfg.agra_layers)
        )
        metrics["loss_agra"] = losses.agra_loss(z, batch["agra_target"], cfg.agra_eps)
        total = total + cfg.lambda_agra * metrics["loss_agra"]
    metrics["loss"] = total
    return total, metrics


def _action_loss(cfg: WAMConfig, params: dict, hidden: dict[int, jax.Array], batch: dict, noise: dict) -> jax.Array:
    """The head's flow-matching loss on the tapped ``hidden`` states of its video pass."""
    a = cfg.action
    guidance = Bridge(cfg.bridge, a.num_blocks).apply(
        {"params": params["bridge"]}, _stack_tokens(hidden, cfg.bridge_sources)
    )
    # ``action_noise_repeats`` (tau, eps) draws per sample share one video pass, bridge and cross K/V.
    repeat = repeat_rows(cfg.action_noise_repeats)
    state = repeat(pad_to(batch["state"] * batch["state_mask"], a.max_state_dim, "batch['state']"))
    actions = repeat(pad_to(batch["actions"].astype(F32), a.max_action_dim, "batch['actions']"))
    action_mask = repeat(pad_to(batch["action_mask"].astype(F32), a.max_action_dim, "batch['action_mask']"))
    tau = noise["action_tau"]
    noisy = flow.interpolate(actions, noise["action_eps"], tau)
    dit, head = ActionDiT(a), {"params": params["action_dit"]}
    kv = jax.tree.map(lambda x: repeat(x, axis=1), dit.apply(head, guidance, method="guidance_kv"))  # [N, B, ...]
    pred = dit.apply(head, kv, state, noisy, tau, repeat(batch["embodiment_id"]), method="velocity")
    return losses.masked_mse(pred, flow.velocity_target(actions, noise["action_eps"]), action_mask)


def repeat_rows(r: int):
    """``x [..., B, ...] -> [..., r * B, ...]`` along ``axis`` (default 0): row ``r' * B + i`` = row ``i``
    (identity for ``r = 1``)."""

    def repeat(x: jax.Array, axis: int = 0) -> jax.Array:
        return x if r == 1 else jnp.concatenate([x] * r, axis=axis)

    return repeat


def draw_sample_noise(cfg: WAMConfig, rng: jax.Array, batch: int, future_latent_shape: tuple[int, ...]):
    """``(action_noise [B, K, max_action_dim], video_noise [B, *future_latent_shape])``."""
    ka, kv = jax.random.split(rng)
    a = cfg.action
    return (
        jax.random.normal(ka, (batch, a.action_horizon, a.max_action_dim), F32),
        jax.random.normal(kv, (batch, *future_latent_shape), F32),
    )


def sample_actions(
    cfg: WAMConfig,
    params: dict[str, Any],
    obs_latents: jax.Array,
    text: jax.Array,
    state: jax.Array,
    embodiment_id: jax.Array,
    *,
    action_noise: jax.Array,
    video_noise: jax.Array,
    state_mask: jax.Array | None = None,
) -> jax.Array:
    """Normalised action chunk ``[B, K, max_action_dim]`` (slice the embodiment's dims).

    ``obs_latents [B, n_cond, h, w, C]`` (the encoded observation), ``video_noise [B, T - n_cond, h, w, C]``
    (the future frames at sigma = 1), ``action_noise [B, K, max_action_dim]``, ``state [B, Ds]``.
    """
    cfg = cfg.validate()
    if obs_latents.shape[1] != cfg.num_condition_frames:
        raise ValueError(
            f"obs_latents has {obs_latents.shape[1]} frames; WAMConfig.num_condition_frames={cfg.num_condition_frames}"
        )
    latents = jnp.concatenate([obs_latents.astype(F32), video_noise.astype(F32)], axis=1)
    b, t = latents.shape[:2]
    cond = condition_mask(cfg, b, t)
    _, hidden = VideoDiT(cfg.video).apply(
        {"params": params["video_dit"]},
        latents,
        frame_sigma(cfg, jnp.ones((b,), F32), cond),
        text,
        condition_mask=cond,
        taps=tuple(sorted(set(cfg.bridge_sources))),
    )
    a = cfg.action
    guidance = Bridge(cfg.bridge, a.num_blocks).apply(
        {"params": params["bridge"]}, _stack_tokens(hidden, cfg.bridge_sources)
    )
    dit = ActionDiT(a)
    kv = dit.apply({"params": params["action_dit"]}, guidance, method="guidance_kv")
    if state_mask is not None:
        state = state * state_mask
    state = pad_to(state.astype(F32), a.max_state_dim, "state")

    def velocity(x, tau):
        return dit.apply({"params": params["action_dit"]}, kv, state, x, tau, embodiment_id, method="velocity")

    return flow.euler_sample(velocity, action_noise, cfg.num_inference_steps)
