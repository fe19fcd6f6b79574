"""``analyze pca``: joint PCA of target-encoder and video-DiT patch features (paper Figure 3).

For each feature type separately, the patch features of the observed frame of every sample are pooled,
one PCA is fitted over all of them, and the first three components become RGB (so colours are
comparable across samples). Target features are the checkpoint's AGRA target (DINOv2 / SigLIP encoder on
the frame, resized to the token grid; or the toy world's segmentation class fractions); video features
are a tapped layer of the action-conditioning pass at sigma = 1 (default: the first aligned layer).
The report adds the explained-variance ratios and the linear CKA between the two feature sets.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import numpy as np

from agra_jax.data.segmentation import segmentation_targets
from agra_jax.diagnostics import metrics
from agra_jax.diagnostics.data import Sample, batch_observation
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import save_grid, upsample, write_json
from agra_jax.models.agra_targets import build_agra_targets
from agra_jax.training.frozen import target_params
from agra_jax.training.targets import TargetSpec


def target_features(passes: Passes, samples: list[Sample]) -> tuple[str, np.ndarray]:
    """``(kind, [B, gh, gw, D])``: the checkpoint's AGRA target on each sample's observed frame."""
    policy = passes.policy
    spec = TargetSpec.from_config(policy.config.target, policy.cfg)
    grid = passes.token_grid[1:]
    if spec.kind == "segmentation":
        if any(s.class_maps is None for s in samples):
            raise ValueError("target.kind='segmentation' needs the toy world's class maps (a toy-world --data)")
        classes = jnp.asarray(np.stack([s.class_maps[:1] for s in samples]))
        return spec.kind, np.asarray(segmentation_targets(classes, spec.dim, grid))[:, 0]

    params = target_params(policy.config, spec)
    video = jnp.asarray(np.stack([s.image for s in samples])[:, None])
    feats = build_agra_targets(spec.module(), {"params": params}, video, token_grid=grid)
    return spec.kind, np.asarray(feats)[:, 0]


def default_layer(cfg) -> int:
    return cfg.agra_layers[0] if cfg.agra else cfg.bridge_sources[len(cfg.bridge_sources) // 2]


def video_features(passes: Passes, samples: list[Sample], layer: int, seed: int) -> np.ndarray:
    """``[B, gh, gw, D]``: layer ``layer`` on the observed latent frame in the sigma = 1 pass."""
    x = passes.inputs(batch_observation(samples))
    _, video_noise = passes.noise(len(samples), seed)
    _, hidden = passes.tokens(passes.encode(x["image"]), video_noise, x["text"], extra_taps=(layer,))
    return np.asarray(hidden[layer])[:, 0]


def run(passes: Passes, samples: list[Sample], out_dir: str, *, seed: int = 0, layer: int | None = None) -> dict:
    layer = default_layer(passes.cfg) if layer is None else int(layer)
    kind, target = target_features(passes, samples)
    video = video_features(passes, samples, layer, seed)
    target_rgb, target_var = metrics.pca_rgb(list(target))
    video_rgb, video_var = metrics.pca_rgb(list(video))
    cka = metrics.linear_cka(target.reshape(-1, target.shape[-1]), video.reshape(-1, video.shape[-1]))
    size = samples[0].image.shape[:2]
    to_img = lambda rgb: np.round(upsample(rgb, size, smooth=False) * 255).astype(np.uint8)  # noqa: E731
    rows = [[s.image, to_img(t), to_img(v)] for s, t, v in zip(samples, target_rgb, video_rgb, strict=True)]
    titles = [f"ep {s.episode_index} t={s.frame_index}" for s in samples]
    png = save_grid(os.path.join(out_dir, "pca.png"), rows, ["frame", f"target ({kind})", f"video L{layer}"], titles)
    report = {
        "command": "pca",
        "seed": seed,
        "target_kind": kind,
        "video_layer": layer,
        "num_samples": len(samples),
        "explained_variance": {"target": target_var.tolist(), "video": video_var.tolist()},
        "linear_cka_target_video": cka,
        "png": str(png),
    }
    write_json(os.path.join(out_dir, "pca.json"), report)
    return report
