"""Ahead-of-time lowering of the train step on abstract inputs (no parameter or batch allocation).

``lower_train_step(task, config, mesh)`` -> ``(lowered, info)`` where ``info`` holds the trainable and
frozen parameter counts and the analytic FLOPs per step. Used by the AOT test on a mocked 8-device
mesh and by ``python -m agra_jax.bench memory`` (compile the result for per-device memory).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec

from agra_jax.models import target_encoders, vae
from agra_jax.training.loop import _rules, build_state_fns, jit_train_step


def abstract_frozen(task) -> tuple[dict, dict]:
    """``(abstract frozen tree, logical specs)`` of the frozen variables, without loading anything."""
    frozen = {"vae": vae.abstract_params(task.vae_cfg)}
    if task.target is not None and task.target.encoder is not None:
        frozen["target"] = target_encoders.abstract_params(task.target.encoder)
    cast = lambda dtype: lambda x: jax.ShapeDtypeStruct(x.shape, jnp.dtype(dtype))  # noqa: E731
    frozen["vae"] = jax.tree_util.tree_map(cast(task.config.vae.dtype), frozen["vae"])
    if "target" in frozen:
        frozen["target"] = jax.tree_util.tree_map(cast(task.config.target.dtype), frozen["target"])
    text = task.config.text
    frozen["text"] = jax.ShapeDtypeStruct((len(task.instructions), text.max_tokens, text.dim), jnp.bfloat16)
    specs = jax.tree_util.tree_map(lambda _: PartitionSpec(), frozen)
    specs["text"] = PartitionSpec(None, None, "text_in")
    return frozen, specs


def abstract_batch(task, global_batch: int) -> dict:
    """``ShapeDtypeStruct`` of every key the task's loader yields (``agra_jax.data.pipeline``)."""
    d, a = task.data_config, task.cfg.action
    h, w = d.image_size
    batch = {
        "video": ((global_batch, d.num_frames, h, w, 3), jnp.uint8),
        "state": ((global_batch, a.max_state_dim), jnp.float32),
        "state_mask": ((global_batch, a.max_state_dim), jnp.float32),
        "actions": ((global_batch, a.action_horizon, a.max_action_dim), jnp.float32),
        "action_mask": ((global_batch, a.action_horizon, a.max_action_dim), jnp.float32),
        "embodiment_id": ((global_batch,), jnp.int32),
        "instruction_id": ((global_batch,), jnp.int32),
        "episode_index": ((global_batch,), jnp.int32),
        "frame_index": ((global_batch,), jnp.int32),
    }
    if task.target is not None and task.target.kind == "segmentation":  # SegmentationIterator's class maps
        batch["target_classes"] = ((global_batch, task.latent_grid[0], h, w), jnp.uint8)
    return {k: jax.ShapeDtypeStruct(shape, dtype) for k, (shape, dtype) in batch.items()}


def lower_train_step(task, config, mesh):
    rules = _rules(config)
    with jax.set_mesh(mesh), nn.logical_axis_rules(rules):
        abstract_state, state_sh, labels, tx, schedules, _ = build_state_fns(task, config, mesh)
        frozen, frozen_specs = abstract_frozen(task)
        frozen_sh = nn.logical_to_mesh_sharding(frozen_specs, mesh, rules)
        batch_sh = NamedSharding(mesh, PartitionSpec(("data", "fsdp")))
        batch = abstract_batch(task, config.train.batch_size)
        jitted = jit_train_step(task, config, tx, labels, schedules, state_sh, frozen_sh, batch_sh, donate=True)
        lowered = jitted.lower(abstract_state, frozen, batch)
    count = lambda tree: int(sum(np.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))  # noqa: E731
    info = {
        "trainable_params": count(abstract_state.params),
        "frozen_params": count({k: v for k, v in frozen.items() if k != "text"}),
        "params_by_group": {k: count(v) for k, v in abstract_state.params.items()},
        "analytic_tflop_per_step": task.flops_per_step(config.train.batch_size) / 1e12,
        "devices": int(mesh.size),
    }
    return lowered, info
