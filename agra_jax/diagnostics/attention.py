"""``analyze attention``: where the action head reads from (paper §3.2 and Figure 5).

The action DiT's cross-attention probabilities, averaged over heads, action tokens and the Euler steps
of the sampler, are projected back to the video token grid ``[T', gh, gw]`` per block and summed over
latent frames (the spatial map). Against the interaction mask of the observed frame (pooled to the
grid: tokens whose block the mask touches, or covers more than ``mask_threshold``):

* **Attention-in-Mask ratio** -- attention mass on mask tokens (``chance`` = fraction of mask tokens);
* **Centroid Error** -- distance in grid units between the map's centroid and the mask's centre.

Writes ``attention.png`` (rows: samples; columns: frame with mask outline, each block, the block mean),
``attention_maps.npz`` (``maps [B, num_blocks, T', gh, gw]``) and ``attention.json``.
"""

from __future__ import annotations

import os

import numpy as np

from agra_jax.diagnostics import metrics
from agra_jax.diagnostics.data import Sample, batch_observation
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import outline, overlay, save_grid, write_json


def attention_maps(passes: Passes, samples: list[Sample], seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(maps [B, num_blocks, T', gh, gw], normalised actions [B, K, Da])`` with seeded noise."""
    x = passes.inputs(batch_observation(samples))
    action_noise, video_noise = passes.noise(len(samples), seed)
    tokens, _ = passes.tokens(passes.encode(x["image"]), video_noise, x["text"])
    actions, att = passes.head(tokens, x["state"], x["embodiment_id"], action_noise)
    att = np.asarray(att).reshape(att.shape[0], att.shape[1], *passes.token_grid)
    return att.transpose(1, 0, 2, 3, 4), np.asarray(actions)


def sample_metrics(spatial: np.ndarray, mask: np.ndarray, threshold: float) -> dict:
    """Metrics of one spatial map ``[gh, gw]`` against a pixel mask ``[H, W]``."""
    tok = metrics.token_mask(mask, spatial.shape, threshold)
    return {
        "in_mask_ratio": metrics.attention_in_mask(spatial, tok),
        "centroid_error": metrics.centroid_error(spatial, mask),
        "chance_ratio": float(tok.mean()),
    }


def run(passes: Passes, samples: list[Sample], out_dir: str, *, seed: int = 0, mask_threshold: float = 0.0) -> dict:
    maps, _ = attention_maps(passes, samples, seed)
    spatial = maps.sum(axis=2)  # [B, num_blocks, gh, gw]
    num_blocks = spatial.shape[1]
    per_sample, rows, titles = [], [], []
    for b, s in enumerate(samples):
        entry = {"episode_index": s.episode_index, "frame_index": s.frame_index, "instruction": s.instruction}
        mask = None if s.masks is None else s.masks[0]
        if mask is not None and mask.any():
            entry["blocks"] = [sample_metrics(spatial[b, j], mask, mask_threshold) for j in range(num_blocks)]
            entry["mean_over_blocks"] = sample_metrics(spatial[b].mean(0), mask, mask_threshold)
        per_sample.append(entry)
        frame = s.image.copy()
        if mask is not None:
            frame[outline(mask)] = (0, 255, 0)
        rows.append([frame] + [overlay(s.image, spatial[b, j], mask=mask) for j in range(num_blocks)])
        rows[-1].append(overlay(s.image, spatial[b].mean(0), mask=mask))
        titles.append(f"ep {s.episode_index} t={s.frame_index}: {s.instruction}")
    cols = ["frame"] + [f"block {j}" for j in range(num_blocks)] + ["mean"]
    png = save_grid(os.path.join(out_dir, "attention.png"), rows, cols, titles)
    np.savez_compressed(os.path.join(out_dir, "attention_maps.npz"), maps=maps)
    scored = [e for e in per_sample if "blocks" in e]
    summary = {}
    if scored:
        for key in ("in_mask_ratio", "centroid_error", "chance_ratio"):
            summary[key] = {
                "per_block": [float(np.mean([e["blocks"][j][key] for e in scored])) for j in range(num_blocks)],
                "mean_over_blocks": float(np.mean([e["mean_over_blocks"][key] for e in scored])),
            }
    report = {
        "command": "attention",
        "seed": seed,
        "mask_threshold": mask_threshold,
        "token_grid": list(passes.token_grid),
        "num_samples": len(samples),
        "num_scored": len(scored),
        "summary": summary,
        "samples": per_sample,
        "png": str(png),
    }
    write_json(os.path.join(out_dir, "attention.json"), report)
    return report
