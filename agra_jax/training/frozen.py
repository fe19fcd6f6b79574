"""Frozen variables of a run (VAE, AGRA target encoder, instruction table) and initial weights.

Weights come from ``config.init.*``: a PyTorch file/directory (converted on the fly, strict), a
``python -m agra_jax.convert to-jax`` directory, or -- for ``init.checkpoint`` -- an earlier stage's
checkpoint step directory (:mod:`agra_jax.training.weights` checks kind and architecture). Empty paths mean
random initialisation, allowed only with ``init.allow_random`` (:mod:`agra_jax.training.inputs`) and logged.
"""

from __future__ import annotations

import logging
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.config.errors import ConfigError
from agra_jax.data.text import load_text_table
from agra_jax.models import vae as vae_lib
from agra_jax.models.target_encoders import abstract_params as target_abstract_params
from agra_jax.models.target_encoders import init_target_encoder
from agra_jax.training.checkpoints import restore_params
from agra_jax.training.mesh import unbox
from agra_jax.training.weights import load_checked

log = logging.getLogger("agra_jax.train")

# The groups a video_only (stage-1) checkpoint trained and passes on; its bridge and action DiT stay at their random
# init, so a joint run seeded from it (any variant: any bridge layout) starts its head from its own train.seed.
STAGE1_GROUPS = ("video_dit", "agra_projector")


def _cast(tree: Any, dtype: str) -> Any:
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.dtype(dtype)), tree)


def vae_params(config, vae_cfg) -> Any:
    """Frozen VAE parameters from ``init.vae`` (or a seeded random init), in ``vae.dtype``."""
    if config.init.vae:
        abstract = vae_lib.abstract_params(vae_cfg)
        params = load_checked("wan_vae", config.init.vae, "init.vae", vae_cfg, abstract, param_dtype="float32")
    else:
        log.warning("init.vae is empty: the Wan2.1 VAE is RANDOMLY initialised (fine for the toy world only)")
        params = unbox(vae_lib.init_vae(vae_cfg, jax.random.PRNGKey(config.train.seed + 1))[1])["params"]
    return _cast(params, config.vae.dtype)


def target_params(config, spec) -> Any:
    """Frozen AGRA target-encoder parameters from ``init.target`` (or a seeded random init)."""
    if config.init.target:
        abstract = target_abstract_params(spec.encoder)
        params = load_checked(
            spec.kind, config.init.target, "init.target", spec.encoder, abstract, param_dtype="float32"
        )
    else:
        log.warning("init.target is empty: the %s target encoder is RANDOMLY initialised", spec.kind)
        params = unbox(init_target_encoder(spec.encoder, jax.random.PRNGKey(config.train.seed + 2))[1])
        params = params["params"]
    return _cast(params, config.target.dtype)


def text_table(config, instructions) -> nn.Partitioned:
    """The instruction table, bf16, feature axis sharded like the first Cosmos projection."""
    table = load_text_table(config.text, instructions, allow_random=config.init.allow_random)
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
        params, saved, _ = restore_params(config.init.checkpoint)
        from_checkpoint = {group: params[group] for group in state.params if group in params}
        if saved.get("train", {}).get("stage") == "video_only":  # its head is an untrained init: this run's own
            from_checkpoint = {g: v for g, v in from_checkpoint.items() if g in STAGE1_GROUPS}
    if config.init.video_dit and "video_dit" in from_checkpoint:
        log.info("init.video_dit=%s not read: init.checkpoint holds the video DiT", config.init.video_dit)
    elif config.init.video_dit:
        abstract = state.params["video_dit"]
        params = load_checked("cosmos", config.init.video_dit, "init.video_dit", task.cfg.video, abstract)
        state = _replace_group(state, "video_dit", params, f"init.video_dit={config.init.video_dit}")
        log.info("initialised video_dit from %s", config.init.video_dit)
    for group, params in from_checkpoint.items():
        state = _replace_group(state, group, params, f"init.checkpoint={config.init.checkpoint}")
        log.info("initialised %s from %s", group, config.init.checkpoint)
    return state
