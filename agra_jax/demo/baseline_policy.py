"""The pixel baseline's checkpoints and its policy, in the interface the closed-loop evaluator drives
(``agra_jax.demo.recipe.evaluate``: ``image_size``, ``sample_actions``, ``sample_normalized``,
``action_noise_shape``, ``video_noise_shape``, as :class:`agra_jax.policy.Policy`).

A run directory ``OUT`` holds ``baseline.json`` (the run's definition: config, model, training settings),
``stats.json`` and the dataset (``recipe.prepare_toyworld_data``), and ``checkpoints/<step>/`` with
``state.msgpack`` (params, EMA params, optimiser state) and ``meta.json`` (step, training seconds, losses).
The policy acts with the EMA params.
"""

from __future__ import annotations

import json
import os
import shutil

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.config.errors import MissingPathError
from agra_jax.config.loader import load_config
from agra_jax.data.hashed_text import hashed_text_table
from agra_jax.data.pipeline import open_mixture
from agra_jax.demo.baseline_data import resolved_data_config
from agra_jax.demo.baseline_model import BaselineConfig, BaselineNet
from agra_jax.models import flow

RUN_FILE = "baseline.json"


def checkpoint_steps(out: str) -> list[int]:
    root = os.path.join(out, "checkpoints")
    if not os.path.isdir(root):
        return []
    return sorted(
        int(d) for d in os.listdir(root) if d.isdigit() and os.path.exists(os.path.join(root, d, "meta.json"))
    )


def save_checkpoint(out: str, step: int, state: dict, meta: dict, keep: int = 2) -> str:
    """Write ``checkpoints/<step>/`` whole or not at all (a temporary directory renamed), keep the last ``keep``."""
    root = os.path.join(out, "checkpoints")
    final, tmp = os.path.join(root, str(step)), os.path.join(root, f".tmp-{step}")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    with open(os.path.join(tmp, "state.msgpack"), "wb") as fh:
        fh.write(flax.serialization.to_bytes(jax.device_get(state)))
    with open(os.path.join(tmp, "meta.json"), "w") as fh:
        json.dump(dict(meta, step=step), fh)
    shutil.rmtree(final, ignore_errors=True)
    os.rename(tmp, final)
    for old in checkpoint_steps(out)[:-keep]:
        shutil.rmtree(os.path.join(root, str(old)), ignore_errors=True)
    return final


def restore_checkpoint(out: str, step: int, target: dict) -> tuple[dict, dict]:
    """``(state shaped as target, meta)`` of ``checkpoints/<step>``."""
    d = os.path.join(out, "checkpoints", str(step))
    with open(os.path.join(d, "state.msgpack"), "rb") as fh:
        state = flax.serialization.from_bytes(target, fh.read())
    with open(os.path.join(d, "meta.json")) as fh:
        return state, json.load(fh)


def read_run(out: str) -> dict:
    path = os.path.join(out, RUN_FILE)
    if not os.path.exists(path):
        raise MissingPathError(f"--out={out}: no {RUN_FILE}; not a pixel-baseline run directory")
    with open(path) as fh:
        return json.load(fh)


def init_params(net: BaselineNet, config, seed: int) -> dict:
    h, w = config.data.image_size
    c = net.cfg
    args = (
        jnp.zeros((1, h, w, 3), jnp.uint8),
        jnp.zeros((1, config.model.max_state_dim), jnp.float32),
        jnp.zeros((1, config.text.max_tokens, config.text.dim), jnp.float32),
        jnp.zeros((1, c.action_horizon, c.action_dim), jnp.float32),
        jnp.ones((1,), jnp.float32),
    )
    return net.init(jax.random.PRNGKey(seed), *args)["params"]


class BaselinePolicy:
    """The latest checkpoint of run ``out`` (or ``step``) as a policy; see the module docstring."""

    def __init__(self, out: str, step: int | None = None):
        run = read_run(out)
        self.config = load_config(run["config"], run["overrides"])
        steps = checkpoint_steps(out)
        if not steps:
            raise MissingPathError(f"--out={out}: no checkpoint under {out}/checkpoints (train first)")
        self.step = steps[-1] if step is None else step
        self.cfg = BaselineConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in run["model"].items()})
        self.net = BaselineNet(self.cfg)
        self.num_inference_steps = int(run["train"]["num_inference_steps"])
        with open(os.path.join(out, "checkpoints", str(self.step), "state.msgpack"), "rb") as fh:
            raw = flax.serialization.msgpack_restore(fh.read())
        self.params = flax.serialization.from_state_dict(init_params(self.net, self.config, 0), raw["ema"])
        self.image_size = tuple(self.config.data.image_size)
        self.normalizer = open_mixture(resolved_data_config(self.config, out)).normalizers[0]
        self._sample = jax.jit(self._sample_fn)

    def action_noise_shape(self, batch: int) -> tuple[int, ...]:
        return (batch, self.cfg.action_horizon, self.cfg.action_dim)

    def video_noise_shape(self, batch: int) -> tuple[int, ...]:
        return (batch, 0)  # no video branch

    def _sample_fn(self, params, image, state, text, noise):
        z = self.net.apply({"params": params}, image, state, text, method="encode")
        if self.cfg.head == "regression":
            return self.net.apply({"params": params}, z, noise, jnp.zeros(noise.shape[:1]), method="head")

        def velocity(x, tau):
            return self.net.apply({"params": params}, z, x, tau, method="head")

        return flow.euler_sample(velocity, noise, self.num_inference_steps)

    def sample_normalized(self, obs: dict, *, action_noise, video_noise=None) -> np.ndarray:
        """Normalised chunks ``[B, K, Da]`` for ``obs`` (``image`` uint8 ``[B, H, W, 3]``, raw ``state [B, Ds]``,
        ``instruction`` B strings)."""
        del video_noise
        image = np.asarray(obs["image"], np.uint8)
        if tuple(image.shape[1:3]) != self.image_size:
            raise ValueError(
                f"obs['image'] must be [B, {self.image_size[0]}, {self.image_size[1]}, 3], got {image.shape}"
            )
        state = self.normalizer.normalize("state", np.asarray(obs["state"], np.float32))
        t = self.config.text
        text = hashed_text_table(list(obs["instruction"]), t.max_tokens, t.dim)
        noise = jnp.asarray(action_noise, jnp.float32)
        return np.asarray(self._sample(self.params, jnp.asarray(image), jnp.asarray(state), jnp.asarray(text), noise))

    def sample_actions(self, obs: dict, *, action_noise, video_noise=None) -> np.ndarray:
        """Raw action chunks ``[B, K, Da]``."""
        normalized = self.sample_normalized(obs, action_noise=action_noise, video_noise=video_noise)
        return self.normalizer.unnormalize("action", normalized)
