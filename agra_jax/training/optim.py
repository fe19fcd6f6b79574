"""Optimizer: global-norm clipping, then per-group AdamW with warm-up-cosine schedules.

Groups are chosen by the top-level key of the trainable parameter dict:
``video_dit`` -> ``"video"``; ``bridge``, ``action_dit``, ``agra_projector`` -> ``"action"``.
A group that the stage freezes gets the label ``"frozen"`` (``optax.set_to_zero``): no optimizer
state is allocated for it and its parameters never change.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import optax

VIDEO_KEYS = ("video_dit",)
ACTION_KEYS = ("bridge", "action_dit", "agra_projector")
STAGES = ("video_only", "joint", "head_finetune")


def trainable_groups(stage: str, freeze_backbone: bool = False) -> dict[str, bool]:
    """Which groups a training stage updates."""
    if stage not in STAGES:
        raise ValueError(f"train.stage={stage!r} unknown; choose one of {STAGES}")
    video = stage in ("video_only", "joint") and not freeze_backbone
    action = stage in ("joint", "head_finetune")
    if stage == "video_only" and freeze_backbone:
        raise ValueError("train.stage='video_only' with model.freeze_backbone=True trains nothing")
    return {"video": video, "action": action}


def group_of(top_key: str) -> str:
    if top_key in VIDEO_KEYS:
        return "video"
    if top_key in ACTION_KEYS:
        return "action"
    raise ValueError(f"parameter group {top_key!r} is neither video ({VIDEO_KEYS}) nor action ({ACTION_KEYS})")


def param_labels(params: Mapping[str, Any], stage: str, freeze_backbone: bool = False) -> dict[str, Any]:
    """A label tree (same structure as ``params``) of ``"video" | "action" | "frozen"``."""
    active = trainable_groups(stage, freeze_backbone)
    labels = {}
    for key, sub in params.items():
        group = group_of(key)
        label = group if active[group] else "frozen"
        if key == "agra_projector" and label == "frozen" and active["video"]:
            label = "video"  # video_only: AGRA is part of the video DiT's loss, its projector learns with it
        labels[key] = jax.tree_util.tree_map(lambda _, label=label: label, sub)
    return labels


def warmup_cosine(peak_lr: float, num_steps: int, warmup_fraction: float, final_fraction: float = 0.0):
    """Linear warm-up over ``warmup_fraction * num_steps`` then cosine decay to ``final_fraction * peak``."""
    warmup = max(1, int(round(warmup_fraction * num_steps)))
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=peak_lr,
        warmup_steps=warmup,
        decay_steps=max(num_steps, warmup + 1),
        end_value=peak_lr * final_fraction,
    )


def make_optimizer(optim_cfg, num_steps: int, labels: Mapping[str, Any]) -> tuple[optax.GradientTransformation, dict]:
    """Build the optax chain; returns ``(tx, schedules)`` with one schedule per active group.

    ``optim_cfg`` fields: ``video_lr``, ``action_lr``, ``warmup_fraction``, ``final_lr_fraction``,
    ``weight_decay_video``, ``weight_decay_action``, ``b1``, ``b2``, ``eps``, ``clip_norm``.
    """
    schedules = {
        "video": warmup_cosine(optim_cfg.video_lr, num_steps, optim_cfg.warmup_fraction, optim_cfg.final_lr_fraction),
        "action": warmup_cosine(optim_cfg.action_lr, num_steps, optim_cfg.warmup_fraction, optim_cfg.final_lr_fraction),
    }
    decay = {"video": optim_cfg.weight_decay_video, "action": optim_cfg.weight_decay_action}

    def adamw(group: str) -> optax.GradientTransformation:
        return optax.adamw(
            schedules[group], b1=optim_cfg.b1, b2=optim_cfg.b2, eps=optim_cfg.eps, weight_decay=decay[group]
        )

    used = set(jax.tree_util.tree_leaves(labels))
    transforms = {g: adamw(g) for g in ("video", "action") if g in used}
    transforms["frozen"] = optax.set_to_zero()
    tx = optax.chain(optax.clip_by_global_norm(optim_cfg.clip_norm), optax.multi_transform(transforms, labels))
    return tx, {g: s for g, s in schedules.items() if g in used}


def group_grad_norms(grads: Mapping[str, Any], labels: Mapping[str, Any]) -> dict[str, jax.Array]:
    """Global L2 norm of the gradient per label group of the groups in ``grads``."""
    out = {}
    for key, sub in grads.items():
        group = jax.tree_util.tree_leaves(labels[key])[0]
        norm_sq = sum(
            jax.numpy.sum(jax.numpy.square(g.astype(jax.numpy.float32))) for g in jax.tree_util.tree_leaves(sub)
        )
        out[group] = out.get(group, 0.0) + norm_sq
    return {f"grad_norm_{g}": jax.numpy.sqrt(v) for g, v in out.items()}
