"""PyTorch reference world action model: diffusers ``CosmosTransformer3DModel`` (hidden states taken
with forward hooks) -> :class:`Bridge` -> :class:`ActionDiT`, plus the AGRA projector, the same
training loss and sampler as ``agra_jax.models.wam``. Exported checkpoints load into this module
(``agra_jax.convert.policy_keymap`` maps the state dict to/from the JAX parameters).

Tensors are channels-last like the JAX side: ``latents [B, T, h, w, C]``; the batch and noise dicts
have the keys of ``agra_jax.models.wam.compute_loss`` / ``draw_noise``. The noise is always passed in
(draw it with ``torch.randn`` or take the JAX draws for parity).
"""

from __future__ import annotations

import torch
from diffusers import CosmosTransformer3DModel
from torch import nn

from agra_jax.models.wam_config import WAMConfig
from agra_jax.torch_ref.action_dit import ActionDiT
from agra_jax.torch_ref.bridge import Bridge
from agra_jax.torch_ref.projector import AGRAProjector


def _pad(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-1] > size:
        raise ValueError(f"tensor has {x.shape[-1]} dims, more than the configured maximum {size}")
    return torch.nn.functional.pad(x, (0, size - x.shape[-1]))


def _expand(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return t.reshape(t.shape + (1,) * (like.ndim - t.ndim))


class WorldActionModel(nn.Module):
    def __init__(self, cfg: WAMConfig):
        super().__init__()
        self.cfg = cfg = cfg.validate()
        kwargs = {k: v for k, v in cfg.video.to_diffusers().items() if not k.startswith("_")}
        self.video_dit = CosmosTransformer3DModel(**kwargs)
        for blk in self.video_dit.transformer_blocks:  # match VideoDiTConfig.qk_norm_eps (diffusers: 1e-5)
            for attn in (blk.attn1, blk.attn2):
                attn.norm_q.eps = attn.norm_k.eps = cfg.video.qk_norm_eps
        self.bridge = Bridge(cfg.bridge, cfg.action.num_blocks)
        self.action_dit = ActionDiT(cfg.action)
        if cfg.agra:
            self.agra_projector = AGRAProjector(
                len(cfg.agra_layers), cfg.video.hidden_size, cfg.projector_dim, cfg.target_dim
            )

    # -- video DiT with hooked taps ----------------------------------------------------------------
    def video_forward(self, latents, sigma, text, cond, taps=()):
        """``latents [B, T, h, w, C]``, ``sigma [B, T]``, ``cond [B, T]`` -> velocity ``[B, T, h, w, C]``,
        ``{layer: [B, T, h/2, w/2, D]}`` (block outputs, with gradients)."""
        b, t, h, w, _ = latents.shape
        captured = {}
        hooks = [
            self.video_dit.transformer_blocks[i].register_forward_hook(
                lambda _m, _i, out, i=i: captured.__setitem__(i, out)
            )
            for i in taps
        ]
        try:
            out = self.video_dit(
                latents.permute(0, 4, 1, 2, 3),
                sigma.reshape(b, 1, t, 1, 1),
                text,
                condition_mask=cond[:, None, :, None, None].expand(-1, 1, -1, h, w),
                padding_mask=latents.new_zeros(1, 1, h, w),  # diffusers repeats it over the batch
                return_dict=False,
            )[0]
        finally:
            for hook in hooks:
                hook.remove()
        _, ph, pw = self.cfg.video.patch_size
        hidden = {i: captured[i].reshape(b, t, h // ph, w // pw, -1) for i in taps}
        return out.permute(0, 2, 3, 4, 1), hidden

    def _cond(self, b: int, t: int, device) -> torch.Tensor:
        return (torch.arange(t, device=device) < self.cfg.num_condition_frames).float()[None].expand(b, -1)

    def _frame_sigma(self, sigma: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        s = sigma.float()[:, None].expand_as(cond)
        if self.cfg.cond_frame_sigma is None:
            return s
        return torch.where(cond > 0, torch.full_like(s, self.cfg.cond_frame_sigma), s)

    @staticmethod
    def _tokens(hidden, layers) -> torch.Tensor:
        return torch.stack([hidden[i].reshape(hidden[i].shape[0], -1, hidden[i].shape[-1]) for i in layers])

    # -- training loss --------------------------------------------------------------------------------
    def compute_loss(self, batch: dict, noise: dict) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        cfg = self.cfg
        x0 = batch["latents"].float()
        b, t = x0.shape[:2]
        cond = self._cond(b, t, x0.device)
        condb = cond.bool()[:, :, None, None, None]
        taps = cfg.pass_taps()
        hidden, metrics = {}, {}
        total = x0.new_zeros(())
        if "video" in taps:
            sigma = noise["video_sigma"].float()
            eps = noise["video_eps"].float()
            s = _expand(sigma, x0)
            x_t = torch.where(condb, x0, (1 - s) * x0 + s * eps)
            text = batch["text"] * noise["text_keep"].to(batch["text"].dtype)[:, None, None]
            vel, hidden["video"] = self.video_forward(x_t, self._frame_sigma(sigma, cond), text, cond, taps["video"])
            target = eps - x0
            pred = torch.where(condb, target, vel)
            metrics["loss_video"] = torch.mean((pred - target) ** 2)
            total = total + cfg.lambda_video * metrics["loss_video"]
        if "action_cond" in taps:
            x_c = torch.where(condb, x0, noise["cond_eps"].float())
            ones = x0.new_ones(b)
            _, hidden["action_cond"] = self.video_forward(
                x_c, self._frame_sigma(ones, cond), batch["text"], cond, taps["action_cond"]
            )
        a = cfg.action
        guidance = self.bridge(self._tokens(hidden[cfg.head_pass], cfg.bridge_sources))
        r = cfg.action_noise_repeats  # row r' * B + i is repeat r' of sample i

        def repeat(x, dim=0):
            return x if r == 1 else torch.cat([x] * r, dim)

        state = repeat(_pad(batch["state"] * batch["state_mask"], a.max_state_dim))
        actions = repeat(_pad(batch["actions"].float(), a.max_action_dim))
        mask = repeat(_pad(batch["action_mask"].float(), a.max_action_dim))
        tau = noise["action_tau"].float()
        eps_a = noise["action_eps"].float()
        noisy = (1 - _expand(tau, actions)) * actions + _expand(tau, actions) * eps_a
        pred = self.action_dit(repeat(guidance, 1), state, noisy, tau, repeat(batch["embodiment_id"]))
        metrics["loss_action"] = torch.sum((pred - (eps_a - actions)) ** 2 * mask) / mask.sum().clamp_min(1.0)
        total = total + cfg.lambda_action * metrics["loss_action"]
        if cfg.agra:
            z = self.agra_projector(torch.stack([hidden[cfg.aligned_pass][i] for i in cfg.agra_layers]))
            y = batch["agra_target"].float().detach()[None]
            cos = (z * y).sum(-1) / (z.norm(dim=-1) * y.norm(dim=-1) + cfg.agra_eps)
            metrics["loss_agra"] = -cos.mean()
            total = total + cfg.lambda_agra * metrics["loss_agra"]
        metrics["loss"] = total
        return total, metrics

    # -- inference ------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample_actions(
        self, obs_latents, text, state, embodiment_id, *, action_noise, video_noise, state_mask=None
    ) -> torch.Tensor:
        """Normalised actions ``[B, K, max_action_dim]``; arguments as ``agra_jax.models.wam.sample_actions``."""
        cfg = self.cfg
        latents = torch.cat([obs_latents.float(), video_noise.float()], dim=1)
        b, t = latents.shape[:2]
        cond = self._cond(b, t, latents.device)
        taps = tuple(sorted(set(cfg.bridge_sources)))
        _, hidden = self.video_forward(latents, self._frame_sigma(latents.new_ones(b), cond), text, cond, taps)
        kv = self.action_dit.guidance_kv(self.bridge(self._tokens(hidden, cfg.bridge_sources)))
        if state_mask is not None:
            state = state * state_mask
        state = _pad(state.float(), cfg.action.max_state_dim)
        x = action_noise.float()
        n = cfg.num_inference_steps
        dt = 1.0 / n
        for k in range(n):
            tau = torch.full((b,), 1.0 - k * dt, dtype=torch.float32, device=x.device)
            x = x - dt * self.action_dit.velocity(kv, state, x, tau, embodiment_id)
        return x
