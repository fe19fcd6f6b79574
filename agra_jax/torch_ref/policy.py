"""The exported PyTorch policy: ``load_policy(DIR) -> TorchPolicy`` for a ``python -m agra_jax.convert
to-torch`` directory (``DIR/video_dit``, ``DIR/vae``, ``DIR/policy``).

``policy.sample_actions(obs, *, action_noise, video_noise) -> actions [B, K, Da]`` takes exactly the JAX
policy's observation dict (``agra_jax.policy``: ``image`` uint8 ``[B, H, W, 3]``, raw ``state [B, Ds]``,
``instruction`` list or ``instruction_id [B]``, ``embodiment_id [B]``) and explicit noise
(``action_noise_shape(B)`` / ``video_noise_shape(B)``). The observation handling (resize, per-embodiment
state normalisation and action un-normalisation) *is* the JAX policy's code, reused unchanged; then:
diffusers ``AutoencoderKLWan`` encode (posterior mean, the config's published ``latents_mean/std``
normalisation), instruction rows from the exported table (or hashed text for unseen instructions when the
run used the ``hashed`` text kind), one diffusers Cosmos pass at sigma = 1, the ``torch_ref`` bridge and
action DiT and ``num_inference_steps`` Euler steps (``WorldActionModel.sample_actions``). Compute is fp32
(a bf16 export is upcast on load).
"""

from __future__ import annotations

import json
import os
import types
from typing import Any

import numpy as np
import torch

from agra_jax.convert import cosmos
from agra_jax.convert.io import read_state_dict
from agra_jax.convert.keymaps import flax_to_torch, torch_to_flax
from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.models.wam_config import WAMConfig
from agra_jax.policy import EmbodimentAssets, Policy
from agra_jax.torch_ref.wam import WorldActionModel

POLICY_FORMAT = "agra_jax.torch_policy/1"


def ensure_cosmos_resize() -> None:
    """Give diffusers' Cosmos module a ``transforms`` when torchvision is absent.

    ``CosmosTransformer3DModel.forward`` resizes the padding mask with
    ``torchvision.transforms.functional.resize(mask, size, NEAREST)`` and imports torchvision only when it is
    installed (the PyPI wheel does not import beside a CPU-only torch, and a policy should not need it).
    For a float ``[B, 1, H, W]`` tensor that call is exactly ``F.interpolate(mode="nearest")``, which this
    namespace provides. A real torchvision, when importable, is left in place.
    """
    from diffusers.models.transformers import transformer_cosmos  # optional: the PyTorch reference

    if getattr(transformer_cosmos, "transforms", None) is not None:
        return

    def resize(tensor: torch.Tensor, size, interpolation=None) -> torch.Tensor:
        return torch.nn.functional.interpolate(tensor, size=list(size), mode="nearest")

    transformer_cosmos.transforms = types.SimpleNamespace(
        functional=types.SimpleNamespace(resize=resize),
        InterpolationMode=types.SimpleNamespace(NEAREST="nearest"),
    )


def _require(path: str, what: str) -> str:
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} missing: not a `python -m agra_jax.convert to-torch` directory ({what})")
    return path


def _video_state(video_dir: str, cfg: WAMConfig, video_format: str) -> dict[str, np.ndarray]:
    """The video DiT tensors under diffusers names (NVIDIA ``net.*`` files are mapped by the Cosmos tables)."""
    state = read_state_dict(video_dir, weights_name="diffusion_pytorch_model")
    if cosmos.detect_format(state) == "nvidia":
        flat = torch_to_flax(
            cosmos.strip_net_prefix(state),
            cosmos.rules("nvidia"),
            cosmos.abstract_params(cfg.video),
            ignore=cosmos.NVIDIA_IGNORE,
            source=video_dir,
        )
        state = flax_to_torch(flat, cosmos.rules("diffusers"))
    elif video_format == "nvidia":
        raise ValueError(f"{video_dir}: config.json says video_format=nvidia but the weights use diffusers keys")
    return state


def _to_torch(state: dict[str, np.ndarray], prefix: str = "") -> dict[str, torch.Tensor]:
    return {prefix + k: torch.from_numpy(np.ascontiguousarray(np.asarray(v, np.float32))) for k, v in state.items()}


class TorchPolicy:
    """See the module docstring. Attributes mirror :class:`agra_jax.policy.Policy`."""

    # Observation handling is the JAX policy's own code (it only reads the attributes set in __init__).
    action_noise_shape = Policy.action_noise_shape
    video_noise_shape = Policy.video_noise_shape
    example_observation = Policy.example_observation
    normalized_inputs = Policy.normalized_inputs
    checked_inputs = Policy.checked_inputs
    unnormalize = Policy.unnormalize

    def __init__(self, model: WorldActionModel, vae, text_table: np.ndarray, meta: dict, device: str = "cpu"):
        self.model, self.vae, self.device = model.eval(), vae.eval(), torch.device(device)
        self.cfg: WAMConfig = model.cfg
        self.text_table = np.asarray(text_table, np.float32)
        self.text = dict(meta["text"])
        assets = meta["assets"]
        self.instructions = list(assets["instructions"])
        self.image_size = tuple(assets["image_size"])
        self.resize_mode = assets.get("resize_mode", "stretch")  # the run's data.resize_mode (older assets: stretch)
        self.latent_grid = tuple(assets["latent_grid"])
        self.embodiments = {e.embodiment_id: e for e in map(EmbodimentAssets.from_json, assets["embodiments"])}
        self.state_dim = max(e.state_dim for e in self.embodiments.values())
        self.action_dim = max(e.action_dim for e in self.embodiments.values())
        self._latents_mean = torch.tensor(vae.config.latents_mean, dtype=torch.float32, device=self.device)
        self._latents_std = torch.tensor(vae.config.latents_std, dtype=torch.float32, device=self.device)

    def _t(self, x: Any, dtype=torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), device=self.device).to(dtype)

    def text_rows(self, obs: dict) -> np.ndarray:
        """``[B, L, D]`` instruction embeddings (same rules as the JAX policy's ``text_rows``)."""
        if "instruction_id" in obs:
            ids = np.asarray(obs["instruction_id"], np.int64).reshape(-1)
            if ids.min() < 0 or ids.max() >= len(self.instructions):
                raise ValueError(f"instruction_id out of range [0, {len(self.instructions)})")
            return self.text_table[ids]
        texts = list(obs["instruction"])
        if self.text["kind"] == "hashed":
            return hashed_text_table(texts, self.text["max_tokens"], self.text["dim"])
        known = {s: i for i, s in enumerate(self.instructions)}
        unknown = [s for s in texts if s not in known]
        if unknown:
            raise ValueError(
                f"instructions not in the policy's text cache: {unknown[:3]}; known: {self.instructions[:5]}"
            )
        return self.text_table[[known[s] for s in texts]]

    @torch.no_grad()
    def encode(self, image: np.ndarray) -> torch.Tensor:
        """uint8 ``[B, H, W, 3]`` -> normalised latents ``[B, 1, h, w, 16]`` (posterior mean)."""
        pixels = self._t(image)[:, None] / 127.5 - 1.0  # [B, 1, H, W, 3], as the JAX policy
        mean = self.vae.encode(pixels.permute(0, 4, 1, 2, 3)).latent_dist.mean
        return (mean.permute(0, 2, 3, 4, 1).float() - self._latents_mean) / self._latents_std

    @torch.no_grad()
    def sample_normalized(self, obs: dict, *, action_noise, video_noise) -> np.ndarray:
        x, text = self.checked_inputs(obs, action_noise, video_noise)
        out = self.model.sample_actions(
            self.encode(x["image"]),
            self._t(text),
            self._t(x["state"]),
            self._t(x["embodiment_id"], torch.long),
            action_noise=self._t(action_noise),
            video_noise=self._t(video_noise),
            state_mask=self._t(x["state_mask"]),
        )
        return out.cpu().numpy()

    def sample_actions(self, obs: dict, *, action_noise, video_noise) -> np.ndarray:
        normalized = self.sample_normalized(obs, action_noise=action_noise, video_noise=video_noise)
        return self.unnormalize(normalized, obs["embodiment_id"])


def load_policy(path: str, *, device: str = "cpu") -> TorchPolicy:
    """Load a ``to-torch`` directory (``path`` or its ``policy/`` subdirectory) strictly, fp32 compute."""
    from diffusers import AutoencoderKLWan  # optional: the PyTorch reference

    path = os.path.abspath(path)
    if os.path.basename(path) == "policy" and not os.path.isdir(os.path.join(path, "policy")):
        path = os.path.dirname(path)
    policy_dir = _require(os.path.join(path, "policy"), "policy weights and config")
    with open(_require(os.path.join(policy_dir, "config.json"), "policy config")) as fh:
        meta = json.load(fh)
    if meta.get("format") != POLICY_FORMAT:
        raise ValueError(f"{policy_dir}/config.json: format {meta.get('format')!r}, expected {POLICY_FORMAT!r}")
    cfg = WAMConfig.from_dict(meta["wam_config"]).validate()
    ensure_cosmos_resize()

    state = _to_torch(read_state_dict(_require(os.path.join(policy_dir, "model.safetensors"), "head weights")))
    video_dir = _require(os.path.join(path, "video_dit"), "video DiT")
    state.update(_to_torch(_video_state(video_dir, cfg, meta.get("video_format", "diffusers")), "video_dit."))
    with torch.device("meta"):
        model = WorldActionModel(cfg)
    try:
        model.load_state_dict(state, strict=True, assign=True)
    except RuntimeError as err:
        raise ValueError(f"{path}: weights do not match policy/config.json's model: {err}") from err
    model = model.float().to(device)

    vae_dir = _require(os.path.join(path, "vae"), "VAE")
    _require(os.path.join(vae_dir, "diffusion_pytorch_model.safetensors"), "VAE weights")
    vae = AutoencoderKLWan.from_pretrained(vae_dir, torch_dtype=torch.float32, use_safetensors=True)
    table_path = _require(os.path.join(policy_dir, "text_table.safetensors"), "instruction table")
    table = read_state_dict(table_path)["text_table"]
    n = len(meta["assets"]["instructions"])
    if table.shape[0] != n:
        raise ValueError(f"{table_path}: {table.shape[0]} rows for {n} instructions in config.json")
    return TorchPolicy(model, vae.to(device), np.asarray(table, np.float32), meta, device)
