"""The deployable JAX policy: ``load_policy(checkpoint) -> Policy``.

``policy.sample_actions(obs, *, action_noise, video_noise) -> actions [B, K, Da]`` (un-normalised)

``obs``: ``image`` uint8 ``[B, H, W, 3]`` (resized to the training resolution, as training resized its videos:
the run's ``data.resize_mode``),
``state`` float32 ``[B, Ds]`` (raw units of the embodiment), ``instruction`` (list of B strings) or
``instruction_id`` int ``[B]``, ``embodiment_id`` int ``[B]``. ``Da``/``Ds`` are the widest embodiment's
dims; each row is un-normalised with its own embodiment's statistics and its padded dims are 0.
Noise is explicit (see ``action_noise_shape`` / ``video_noise_shape``), so results are reproducible
and comparable with the PyTorch policy (``agra_jax.torch_ref.policy.load_policy``).
"""

from __future__ import annotations

import dataclasses
import functools
import os
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from agra_jax.config.errors import MissingPathError
from agra_jax.config.saved import saved_config
from agra_jax.config.typed import wam_config_from
from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.data.resize import resize
from agra_jax.data.text import load_text_table
from agra_jax.models import vae as vae_lib
from agra_jax.models.wam import sample_actions
from agra_jax.models.wam_config import WAMConfig
from agra_jax.training.checkpoints import ASSETS_FORMAT, restore_params
from agra_jax.training.fingerprints import run_inputs, verify
from agra_jax.training.frozen import vae_params


@dataclasses.dataclass(frozen=True)
class EmbodimentAssets:
    name: str
    embodiment_id: int
    state_dim: int
    action_dim: int
    state_offset: np.ndarray
    state_scale: np.ndarray
    state_clip: np.ndarray
    action_offset: np.ndarray
    action_scale: np.ndarray

    @staticmethod
    def from_json(d: dict) -> EmbodimentAssets:
        arr = lambda k: np.asarray(d[k], np.float64)  # noqa: E731
        return EmbodimentAssets(
            d["name"],
            int(d["embodiment_id"]),
            int(d["state_dim"]),
            int(d["action_dim"]),
            arr("state_offset"),
            arr("state_scale"),
            np.asarray(d["state_clip"], bool),
            arr("action_offset"),
            arr("action_scale"),
        )


def resolve_checkpoint(path: str) -> str:
    """A step directory, or a workdir / checkpoints dir (-> its latest complete step)."""
    path = os.path.abspath(path)
    if os.path.isdir(os.path.join(path, "params")):
        return path
    for root in (os.path.join(path, "checkpoints"), path):
        if os.path.isdir(root):
            steps = sorted(
                int(d) for d in os.listdir(root) if d.isdigit() and os.path.isdir(os.path.join(root, d, "params"))
            )
            if steps:
                return os.path.join(root, str(steps[-1]))
    raise MissingPathError(
        f"--checkpoint={path}: no checkpoint under {path} (expected <step>/params or checkpoints/<step>/params); "
        "give a training workdir or one of its checkpoints/<step> directories"
    )


class Policy:
    """See the module docstring."""

    def __init__(
        self,
        cfg: WAMConfig,
        params: dict,
        vae_cfg: vae_lib.VAEConfig,
        vae_params: Any,
        text_table: np.ndarray,
        assets: dict,
        config: ml_collections.ConfigDict,
    ):
        self.cfg, self.params, self.vae_cfg, self.vae_params = cfg, params, vae_cfg, vae_params
        self.config = config
        self.text_table = jnp.asarray(text_table, jnp.float32)
        self.instructions = list(assets["instructions"])
        self.image_size = tuple(assets["image_size"])
        self.resize_mode = assets.get("resize_mode", "stretch")  # the run's data.resize_mode (older assets: stretch)
        self.latent_grid = tuple(assets["latent_grid"])
        self.embodiments = {e.embodiment_id: e for e in map(EmbodimentAssets.from_json, assets["embodiments"])}
        self.state_dim = max(e.state_dim for e in self.embodiments.values())
        self.action_dim = max(e.action_dim for e in self.embodiments.values())

    # ------------------------------------------------------------------ shapes and examples
    def action_noise_shape(self, batch: int) -> tuple[int, ...]:
        return (batch, self.cfg.action.action_horizon, self.cfg.action.max_action_dim)

    def video_noise_shape(self, batch: int) -> tuple[int, ...]:
        t, h, w = self.latent_grid
        return (batch, t - self.cfg.num_condition_frames, h, w, self.cfg.video.latent_channels)

    def example_observation(self, batch: int = 1, seed: int = 0) -> dict:
        g = np.random.default_rng(seed)
        ids = sorted(self.embodiments)
        emb = np.asarray([ids[i % len(ids)] for i in range(batch)], np.int32)
        return {
            "image": g.integers(0, 256, (batch, *self.image_size, 3), dtype=np.uint8),
            "state": g.standard_normal((batch, self.state_dim)).astype(np.float32),
            "instruction": [self.instructions[i % len(self.instructions)] for i in range(batch)],
            "embodiment_id": emb,
        }

    # ------------------------------------------------------------------ inference
    def text_rows(self, obs: dict) -> jax.Array:
        """``[B, L, D]`` text embeddings: table rows by ``instruction_id`` / known instruction, or -- with the
        ``hashed`` text kind -- computed for any instruction (unseen ones included)."""
        if "instruction_id" in obs:
            ids = np.asarray(obs["instruction_id"], np.int32).reshape(-1)
            if ids.min() < 0 or ids.max() >= len(self.instructions):
                raise ValueError(f"instruction_id out of range [0, {len(self.instructions)})")
            return jnp.take(self.text_table, jnp.asarray(ids), axis=0)
        texts = list(obs["instruction"])
        if self.config.text.kind == "hashed":
            return jnp.asarray(hashed_text_table(texts, self.config.text.max_tokens, self.config.text.dim))
        known = {s: i for i, s in enumerate(self.instructions)}
        unknown = [s for s in texts if s not in known]
        if unknown:
            raise ValueError(
                f"instructions not in the policy's text cache: {unknown[:3]}; known: {self.instructions[:5]}"
            )
        return jnp.take(self.text_table, jnp.asarray([known[s] for s in texts]), axis=0)

    def normalized_inputs(self, obs: dict) -> dict:
        """Validate ``obs`` and return the model's numpy inputs (normalised state, ids, image)."""
        image = np.asarray(obs["image"])
        if image.ndim != 4 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"obs['image'] must be uint8 [B, H, W, 3], got {image.dtype} {image.shape}")
        b = image.shape[0]
        if tuple(image.shape[1:3]) != self.image_size:
            image = resize(image, self.image_size, self.resize_mode)
        emb = np.asarray(obs["embodiment_id"], np.int32).reshape(-1)
        bad = sorted(set(emb.tolist()) - set(self.embodiments))
        if bad or len(emb) != b:
            raise ValueError(
                f"embodiment_id {bad or emb.tolist()} unknown or wrong length; known {sorted(self.embodiments)}"
            )
        state_in = np.asarray(obs["state"], np.float32)
        if state_in.ndim != 2 or state_in.shape[0] != b:
            raise ValueError(f"obs['state'] must be [B, Ds] with B={b}, got {state_in.shape}")
        state = np.zeros((b, self.cfg.action.max_state_dim), np.float32)
        mask = np.zeros_like(state)
        for i, e in enumerate(emb):
            a = self.embodiments[int(e)]
            if state_in.shape[1] < a.state_dim:
                raise ValueError(f"obs['state'] has {state_in.shape[1]} dims; embodiment {a.name} needs {a.state_dim}")
            y = (state_in[i, : a.state_dim] - a.state_offset) / a.state_scale
            state[i, : a.state_dim] = np.where(a.state_clip, np.clip(y, -1, 1), y)
            mask[i, : a.state_dim] = 1.0
        return {"image": image, "state": state, "state_mask": mask, "embodiment_id": emb}

    @functools.cached_property
    def _sample(self):
        cfg, vae = self.cfg, vae_lib.WanVAE(self.vae_cfg)

        def run(params, vae_params, text, image, state, state_mask, emb, action_noise, video_noise):
            pixels = vae_lib.pixels_to_unit(image[:, None])
            latents = vae_lib.normalize(vae.apply({"params": vae_params}, pixels, method="encode"))
            return sample_actions(
                cfg,
                params,
                latents,
                text,
                state,
                emb,
                action_noise=action_noise,
                video_noise=video_noise,
                state_mask=state_mask,
            )

        return jax.jit(run)

    def checked_inputs(self, obs: dict, action_noise, video_noise) -> tuple[dict, Any]:
        """``(normalized_inputs(obs), text_rows(obs))`` after checking the noise and text batch shapes
        (shared with :class:`agra_jax.torch_ref.policy.TorchPolicy`)."""
        x = self.normalized_inputs(obs)
        b = x["image"].shape[0]
        if tuple(np.shape(action_noise)) != self.action_noise_shape(b):
            raise ValueError(f"action_noise shape {np.shape(action_noise)} != {self.action_noise_shape(b)}")
        if tuple(np.shape(video_noise)) != self.video_noise_shape(b):
            raise ValueError(f"video_noise shape {np.shape(video_noise)} != {self.video_noise_shape(b)}")
        text = self.text_rows(obs)
        if text.shape[0] != b:
            raise ValueError(f"{text.shape[0]} instructions for a batch of {b} images")
        return x, text

    def sample_normalized(self, obs: dict, *, action_noise, video_noise) -> np.ndarray:
        x, text = self.checked_inputs(obs, action_noise, video_noise)
        out = self._sample(
            self.params,
            self.vae_params,
            text,
            x["image"],
            x["state"],
            x["state_mask"],
            x["embodiment_id"],
            jnp.asarray(action_noise, jnp.float32),
            jnp.asarray(video_noise, jnp.float32),
        )
        return np.asarray(out)

    def unnormalize(self, normalized: np.ndarray, embodiment_id) -> np.ndarray:
        out = np.zeros((*normalized.shape[:2], self.action_dim), np.float32)
        for i, e in enumerate(np.asarray(embodiment_id).reshape(-1)):
            a = self.embodiments[int(e)]
            out[i, :, : a.action_dim] = normalized[i, :, : a.action_dim] * a.action_scale + a.action_offset
        return out

    def sample_actions(self, obs: dict, *, action_noise, video_noise) -> np.ndarray:
        normalized = self.sample_normalized(obs, action_noise=action_noise, video_noise=video_noise)
        return self.unnormalize(normalized, obs["embodiment_id"])


# The inputs a policy reads again besides the checkpoint (verified against the checkpoint's fingerprints).
POLICY_INPUTS = ("init.vae", "text.path")


def restore_policy_inputs(step_dir: str) -> dict[str, Any]:
    """Everything a policy needs from checkpoint step dir ``step_dir``, checked: ``params``, ``config_json`` (as
    saved), ``config`` (laid over today's base), ``cfg`` (WAMConfig), ``assets``, ``vae_cfg``, ``vae_params`` and
    ``text_table`` -- the VAE and text cache only after their files are verified to be the ones training used."""
    params, config_json, assets = restore_params(step_dir)
    if assets.get("format") != ASSETS_FORMAT:
        raise ValueError(
            f"{step_dir}/stats holds no policy assets (format {assets.get('format')!r}, want {ASSETS_FORMAT})"
        )
    config = saved_config(config_json)  # fields newer than the checkpoint take their defaults
    inputs = {k: v for k, v in run_inputs(config, "", target=False).items() if k in POLICY_INPUTS}
    verify(assets.get("fingerprints"), inputs, f"checkpoint {step_dir}")
    cfg = wam_config_from(config)
    vae_cfg = vae_lib.vae_config(config.vae.preset, param_dtype=config.vae.dtype, dtype=config.vae.dtype)
    table = load_text_table(config.text, assets["instructions"], allow_random=config.init.allow_random)
    return {
        "step_dir": step_dir,
        "params": params,
        "config_json": config_json,
        "config": config,
        "cfg": cfg,
        "assets": assets,
        "vae_cfg": vae_cfg,
        "vae_params": vae_params(config, vae_cfg),
        "text_table": table,
    }


def load_policy(checkpoint: str) -> Policy:
    """Build the policy from a training checkpoint (step dir or workdir), in this one process."""
    ck = restore_policy_inputs(resolve_checkpoint(checkpoint))
    args = ("cfg", "params", "vae_cfg", "vae_params", "text_table", "assets", "config")
    return Policy(*(ck[k] for k in args))
