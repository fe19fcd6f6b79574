"""The WAM training task: builds every module from the config, validates the whole config before
anything compiles, and provides what the loop needs (see :func:`agra_jax.training.loop.train`):

* ``init_params(rng)`` -> boxed trainable params ``{video_dit, bridge, action_dit, agra_projector}``;
* ``init_frozen()`` -> boxed frozen variables ``{vae, target (AGRA encoder), text (instruction table)}``;
* ``loss_fn(params, frozen, batch, rng)``: uint8 video -> frozen VAE -> normalised latents; frozen
  target encoder on the first pixel frame of each latent frame -> AGRA targets; ``instruction_id`` ->
  text rows; then :func:`agra_jax.models.wam.compute_loss`;
* ``data_iterator``, ``flops_per_step``, ``load_initial_params``, ``stats``.
"""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp

from agra_jax.config.errors import ConfigError
from agra_jax.config.typed import data_config_from, wam_config_from
from agra_jax.data.normalize import load_stats
from agra_jax.models import vae as vae_lib
from agra_jax.models.agra_targets import build_agra_targets, latent_frame_indices
from agra_jax.models.wam import WorldActionModel, _dummy_inputs, compute_loss
from agra_jax.training import flops as flops_lib
from agra_jax.training.checkpoints import ASSETS_FORMAT
from agra_jax.training.fingerprints import run_fingerprints
from agra_jax.training.frozen import init_frozen, load_initial_params
from agra_jax.training.inputs import check_inputs
from agra_jax.training.metrics import parse_loggers
from agra_jax.training.optim import trainable_groups
from agra_jax.training.targets import TargetSpec

log = logging.getLogger("agra_jax.train")


class WAMTask:
    """Everything the training loop needs for the world action model (see the module docstring)."""

    def __init__(self, config, workdir: str):
        self.config, self.workdir = config, workdir
        self.data_config = data_config_from(config, workdir)
        self.cfg = wam_config_from(config)
        self.stage = config.train.stage
        self.groups = trainable_groups(self.stage, self.cfg.freeze_backbone)
        self.freeze_backbone = self.cfg.freeze_backbone
        # The loss the step differentiates. With the video DiT frozen (head_finetune, freeze_backbone),
        # L_video has no gradient and L_agra reaches only the AGRA projector, which the policy never
        # uses: both are dropped, and with them the video pass (head_pass="action_cond"), the target
        # encoder and the VAE encoding of the future frames.
        # In video_only the head is frozen at its initialisation: L_act would only train the video DiT through a
        # random head, so it is dropped, and with it the head (and the sigma = 1 pass unless AGRA aligns it).
        if not self.groups["video"]:
            self.loss_cfg = self.cfg.replace(lambda_video=0.0, agra=False)
        elif not self.groups["action"]:
            self.loss_cfg = self.cfg.replace(lambda_action=0.0)
        else:
            self.loss_cfg = self.cfg
        self.vae_cfg = vae_lib.vae_config(config.vae.preset, param_dtype=config.vae.dtype, dtype=config.vae.dtype)
        self.target = TargetSpec.from_config(config.target, self.cfg) if self.loss_cfg.agra else None
        self._check_shapes()
        check_inputs(config, target_encoder=self.uses_target_encoder)
        parse_loggers(config.train.loggers)  # an unknown logger, or wandb not installed, stops the run here
        self.stats = self._policy_assets()
        self.instructions = self.stats["instructions"]
        self.model = WorldActionModel(self.cfg)

    def _policy_assets(self) -> dict:
        """What inference needs besides weights: vocabulary, shapes and per-embodiment normalisation."""
        from agra_jax.data.pipeline import open_mixture  # grain: not on the GPU image (synthetic benches)

        mix = open_mixture(self.data_config)
        embodiments = []
        for i, (src, norm) in enumerate(zip(mix.sources, mix.normalizers, strict=True)):
            embodiments.append(
                {
                    "name": self.data_config.sources[i].name,
                    "embodiment_id": self.data_config.embodiment_id(i),
                    "state_dim": src.state_dim,
                    "action_dim": src.action_dim,
                    "state_offset": norm.offset["state"].tolist(),
                    "state_scale": norm.scale["state"].tolist(),
                    "state_clip": norm.clip["state"].tolist(),
                    "action_offset": norm.offset["action"].tolist(),
                    "action_scale": norm.scale["action"].tolist(),
                }
            )
        bad = [e["embodiment_id"] for e in embodiments if not 0 <= e["embodiment_id"] < self.cfg.action.num_embodiments]
        if bad:
            raise ConfigError(
                f"embodiment ids {bad} out of range for model.num_embodiments={self.cfg.action.num_embodiments}"
            )
        return {
            "format": ASSETS_FORMAT,
            "instructions": list(mix.vocab),
            "image_size": list(self.data_config.image_size),
            "resize_mode": self.data_config.resize_mode,
            "num_frames": self.data_config.num_frames,
            "latent_grid": list(self.latent_grid),
            "embodiments": embodiments,
            "skipped_episodes": mix.skipped_episodes,  # data.skip_bad_episodes; in metrics.jsonl too
            "stats": load_stats(self.data_config.stats_path) if self.data_config.stats_path else {},
            # the VAE / target / text cache / stats files as found now (agra_jax.training.fingerprints)
            "fingerprints": run_fingerprints(self.config, self.workdir, target=self.uses_target_encoder),
        }

    @property
    def uses_target_encoder(self) -> bool:
        """Whether the loss runs a frozen AGRA target encoder (read from ``init.target``)."""
        return self.target is not None and self.target.encoder is not None

    # ---------------------------------------------------------------- validation
    def _check_shapes(self) -> None:
        d, m, a = self.data_config, self.config.model, self.cfg.action
        if d.action_horizon != a.action_horizon:
            raise ConfigError(f"data.action_horizon={d.action_horizon} != model.action_horizon={a.action_horizon}")
        h, w = d.image_size
        f = self.vae_cfg.spatial_compression * self.cfg.video.patch_size[1]
        if h % f or w % f:
            raise ConfigError(f"data.image_size={tuple(d.image_size)} must be multiples of {f} (VAE x patch)")
        latent = self.vae_cfg.latent_shape((1, d.num_frames, h, w, 3))
        self.latent_grid = tuple(latent[1:4])
        self.cfg.video.validate_input((1, *self.latent_grid, self.cfg.video.latent_channels))
        if self.latent_grid[0] <= self.cfg.num_condition_frames:
            raise ConfigError(f"data.num_frames={d.num_frames} gives no future latent frame to predict")
        if d.max_state_dim and d.max_state_dim > a.max_state_dim:
            raise ConfigError(f"data.max_state_dim={d.max_state_dim} > model.max_state_dim={a.max_state_dim}")
        if d.max_action_dim and d.max_action_dim > a.max_action_dim:
            raise ConfigError(f"data.max_action_dim={d.max_action_dim} > model.max_action_dim={a.max_action_dim}")
        text_w = self.cfg.video.text_in_dim if self.cfg.video.use_crossattn_projection else self.cfg.video.text_dim
        if self.config.text.dim != text_w:
            raise ConfigError(f"text.dim={self.config.text.dim} != the video DiT's text input width {text_w}")
        if self.config.train.stage == "video_only" and m.lambda_video <= 0:
            raise ConfigError("train.stage='video_only' with model.lambda_video=0 has nothing to learn")

    # ---------------------------------------------------------------- parameters
    def init_params(self, rng: jax.Array) -> dict:
        grid = tuple(g // p for g, p in zip(self.latent_grid, self.cfg.video.patch_size, strict=True))
        return self.model.init(rng, *_dummy_inputs(self.cfg, grid, 4))["params"]

    def init_frozen(self) -> dict:
        return init_frozen(self)

    def load_initial_params(self, state):
        return load_initial_params(self, state)

    # ---------------------------------------------------------------- the loss
    def model_inputs(self, frozen: dict, batch: dict) -> dict:
        """uint8 video etc. -> the :func:`compute_loss` batch (latents, text, agra_target, ...)."""
        video = batch["video"]
        pixels = vae_lib.pixels_to_unit(video)
        vae = vae_lib.WanVAE(self.vae_cfg)
        if "video" in self.loss_cfg.pass_taps():
            latents = vae_lib.normalize(vae.apply({"params": frozen["vae"]}, pixels, method="encode"))
        else:  # only the condition frames are read (the future ones are noise): the causal VAE's first
            # latent frames depend only on their own pixel frames; zeros stand in for the future ones.
            c = self.loss_cfg.num_condition_frames
            n_pixels = self.vae_cfg.video_shape((1, c, 1, 1, self.vae_cfg.z_dim))[1]
            cond = vae_lib.normalize(vae.apply({"params": frozen["vae"]}, pixels[:, :n_pixels], method="encode"))
            future = (cond.shape[0], self.latent_grid[0] - c, *cond.shape[2:])
            latents = jnp.concatenate([cond, jnp.zeros(future, cond.dtype)], axis=1)
        inputs = {
            "latents": jax.lax.stop_gradient(latents),
            "text": jnp.take(frozen["text"], batch["instruction_id"], axis=0).astype(jnp.float32),
            **{k: batch[k] for k in ("state", "state_mask", "actions", "action_mask", "embodiment_id")},
        }
        if self.target is not None:
            grid = latents.shape[2] // self.cfg.video.patch_size[1], latents.shape[3] // self.cfg.video.patch_size[2]
            if self.target.kind == "segmentation":
                # imported here: the toy world's class maps import agra_jax.toyworld (PIL, PyAV), which the
                # benchmarks of other targets must not need
                from agra_jax.data.segmentation import segmentation_targets

                inputs["agra_target"] = segmentation_targets(
                    batch["target_classes"], self.target.dim, grid, self.target.instructed_weight
                )
            else:
                encoder = self.target.module()
                inputs["agra_target"] = build_agra_targets(
                    encoder, {"params": frozen["target"]}, video, token_grid=grid
                )
        return inputs

    def loss_fn(self, params, frozen, batch, rng):
        return compute_loss(self.loss_cfg, params, self.model_inputs(frozen, batch), rng)

    # ---------------------------------------------------------------- data
    def data_iterator(self, local_batch: int, process_index: int, process_count: int):
        from agra_jax.data.pipeline import make_train_iterator  # grain: not on the GPU image (synthetic benches)

        it = make_train_iterator(
            self.data_config,
            batch_size_per_process=local_batch,
            process_index=process_index,
            process_count=process_count,
            seed=self.config.train.seed,
        )
        if self.target is not None and self.target.kind == "segmentation":
            from agra_jax.data.segmentation import SegmentationIterator  # toy world only (see model_inputs)

            frames = latent_frame_indices(self.data_config.num_frames) * self.data_config.frame_stride
            return SegmentationIterator(it, self.data_config, frames, instructed=self.target.instructed_weight > 0)
        return it

    # ---------------------------------------------------------------- accounting
    def flops_per_step(self, global_batch: int) -> float:
        cfg, a, b = self.cfg, self.cfg.action, self.cfg.bridge
        t, h, w = self.latent_grid
        text_len = self.config.text.max_tokens
        video_fwd = flops_lib.video_dit_forward(cfg.video, (t, h, w), text_len)
        passes = len(self.loss_cfg.pass_taps())
        video_mult = 3 if self.groups["video"] else 1
        n_tokens = t * (h // cfg.video.patch_size[1]) * (w // cfg.video.patch_size[2])
        bridge_layer = flops_lib.transformer_layer(n_tokens, b.width, b.width * b.ff_mult)
        bridge = len(cfg.bridge_sources) * b.num_layers * bridge_layer
        n_action = 1 + a.num_future_tokens + a.action_horizon
        head_layer = flops_lib.transformer_layer(
            n_action, a.hidden_size, a.hidden_size * a.ff_mult, n_ctx=n_tokens, d_ctx=a.cross_attention_dim
        )
        head = a.num_blocks * head_layer
        action_mult = (3 if self.groups["action"] else 1) if self.loss_cfg.lambda_action > 0 else 0
        per_sample = video_fwd * passes * video_mult + (bridge + head) * action_mult
        if self.target is not None and self.target.kind != "segmentation":
            per_sample += self.target.forward_flops(t)
        return float(per_sample * global_batch)


def build_task(config, workdir: str) -> WAMTask:
    return WAMTask(config, workdir)
