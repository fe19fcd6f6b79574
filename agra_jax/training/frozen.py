"""Frozen variables of a run (VAE, AGRA target encoder, instruction table) and initial weights.

Weights come from ``config.init.*``: a PyTorch file/directory (converted on the fly, strict), a
``python -m agra_jax.convert to-jax`` directory, or -- for ``init.checkpoint`` -- an earlier stage's
checkpoint step directory. Empty paths mean random initialisation, which is logged loudly for the
frozen encoders (no pretrained weights can be downloaded here; the toy-world demo runs that way).
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models import vae as vae_lib
from agra_jax.models.target_encoders import init_target_encoder
from agra_jax.models.video_dit_config import ConfigError
from agra_jax.training.mesh import unbox
from agra_jax.training.text import load_text_table

log = logging.getLogger("agra_jax.train")

# The groups a video_only (stage-1) checkpoint trained and passes on; its bridge and action DiT stay at their random
# init, so a joint run seeded from it (any variant: any bridge layout) starts its head from its own train.seed.
STAGE1_GROUPS = ("video_dit", "agra_projector")

# Fields that do not change the parameter tree (compute choices): ignored when matching configs.
_COMPUTE_FIELDS = {"dtype", "param_dtype", "remat", "attention_impl", "qk_norm_eps"}


def _load_weights(kind: str, path: str, **overrides: Any):
    """``(config dict, params)``; ``overrides`` go to the PyTorch loader (``param_dtype="float32"`` keeps the
    file's values exact: the VAE / encoder loaders default to bf16, and the caller casts to the run's dtype)."""
    from agra_jax.convert import load_torch
    from agra_jax.convert.jax_params import is_converted, load_converted

    if is_converted(path):
        _, cfg, params = load_converted(path, expected_kind=kind)
        return cfg, params
    module, variables = load_torch(kind, path, **overrides)
    return dataclasses.asdict(module.cfg), variables["params"]


def _check_same_architecture(what: str, loaded: dict, expected: Any, path: str) -> None:
    want = dataclasses.asdict(expected)
    diff = {
        k: (loaded[k], want[k])
        for k in want
        if k in loaded and k not in _COMPUTE_FIELDS and _norm(loaded[k]) != _norm(want[k])
    }
    if diff:
        raise ConfigError(f"{what} weights at {path} do not match the configured architecture: {diff} (loaded, config)")


def _norm(v: Any) -> Any:
    return tuple(v) if isinstance(v, list | tuple) else v


def _cast(tree: Any, dtype: str) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.dtype(dtype)), tree)


def vae_params(config, vae_cfg) -> Any:
    """Frozen VAE parameters from ``init.vae`` (or a seeded random init), in ``vae.dtype``."""
    if config.init.vae:
        cfg, params = _load_weights("wan_vae", config.init.vae, param_dtype="float32")
        _check_same_architecture("init.vae", cfg, vae_cfg, config.init.vae)
    else:
        log.warning("init.vae is empty: the Wan2.1 VAE is RANDOMLY initialised (fine for the toy world only)")
        params = unbox(vae_lib.init_vae(vae_cfg, jax.random.PRNGKey(config.train.seed + 1))[1])["params"]
    return _cast(params, config.vae.dtype)


def target_params(config, spec) -> Any:
    """Frozen AGRA target-encoder parameters from ``init.target`` (or a seeded random init)."""
    if config.init.target:
        cfg, params = _load_weights(spec.kind, config.init.target, param_dtype="float32")
        _check_same_architecture("init.target", cfg, spec.encoder, config.init.target)
    else:
        log.warning("init.target is empty: the %s target encoder is RANDOMLY initialised", spec.kind)
        params = unbox(init_target_encoder(spec.encoder, jax.random.PRNGKey(config.train.seed + 2))[1])
        params = params["params"]
    return _cast(params, config.target.dtype)


def text_table(config, instructions) -> nn.Partitioned:
    """The instruction table, bf16, feature axis sharded like the first Cosmos projection."""
    table = load_text_table(config.text, instructions)
    return nn.Partitioned(jnp.asarray(table, jnp.bfloat16), names=(None, None, "text_in"))


def init_frozen(task) -> dict:
    """``{"vae": params, "target": params (AGRA with an encoder), "text": Partitioned table}``."""
    out: dict[str, Any] = {"vae": vae_params(task.config, task.vae_cfg)}
    if task.target is not None and task.target.encoder is not None:
        out["target"] = target_params(task.config, task.target)
    out["text"] = text_table(task.config, task.instructions)
    return out


def _replace_group(state, group: str, new: Any, source: str):
    old = state.params[group]
    flat_old = jax.tree_util.tree_leaves_with_path(old)
    flat_new = dict(jax.tree_util.tree_leaves_with_path(new))
    if set(p for p, _ in flat_old) != set(flat_new):
        missing = sorted(str(p) for p, _ in flat_old if p not in flat_new)[:5]
        raise ConfigError(f"{source}: parameter tree of {group!r} differs from the model (e.g. missing {missing})")
    for path, leaf in flat_old:
        if tuple(np.shape(flat_new[path])) != tuple(leaf.shape):
            raise ConfigError(f"{source}: {group}{path} has shape {np.shape(flat_new[path])}, model {leaf.shape}")
    placed = jax.tree_util.tree_map(lambda n, o: jax.device_put(jnp.asarray(n, o.dtype), o.sharding), new, old)
    params = dict(state.params, **{group: placed})
    ema = state.ema_params
    if ema is not None:
        ema = dict(ema, **{group: jax.tree_util.tree_map(jnp.copy, placed)})
    return state.replace(params=params, ema_params=ema)


def load_initial_params(task, state):
    """Fill ``state.params`` from ``init.checkpoint`` (an earlier stage's step dir) and ``init.video_dit``
    (public base weights): the checkpoint wins for every group it holds (a ``video_only`` checkpoint: only the
    video DiT and, when stage 1 trained AGRA, its projector), so a stage-3 run that keeps the
    stage-1 command line (``init.video_dit`` set) continues from the stage-2 video DiT, not the base weights;
    the base weights are then not read at all (a full 2B Cosmos read at real scale)."""
    config = task.config
    from_checkpoint: dict[str, Any] = {}
    if config.init.checkpoint:
        from agra_jax.training.checkpoints import restore_params

        params, saved, _ = restore_params(config.init.checkpoint)
        from_checkpoint = {group: params[group] for group in state.params if group in params}
        if saved.get("train", {}).get("stage") == "video_only":  # its head is an untrained init: this run's own
            from_checkpoint = {g: v for g, v in from_checkpoint.items() if g in STAGE1_GROUPS}
    if config.init.video_dit and "video_dit" in from_checkpoint:
        log.info("init.video_dit=%s not read: init.checkpoint holds the video DiT", config.init.video_dit)
    elif config.init.video_dit:
        cfg, params = _load_weights("cosmos", config.init.video_dit)
        _check_same_architecture("init.video_dit", cfg, task.cfg.video, config.init.video_dit)
        state = _replace_group(state, "video_dit", params, f"init.video_dit={config.init.video_dit}")
        log.info("initialised video_dit from %s", config.init.video_dit)
    for group, params in from_checkpoint.items():
        state = _replace_group(state, group, params, f"init.checkpoint={config.init.checkpoint}")
        log.info("initialised %s from %s", group, config.init.checkpoint)
    return state
