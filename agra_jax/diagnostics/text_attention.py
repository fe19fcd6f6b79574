"""``analyze text-attention``: where each word of the instruction looks in the video DiT, layer by layer (the paper's
appendix figure of text-to-video cross-attention per Cosmos layer, the reason AGRA aligns layer 8).

The head's video pass (sigma = 1 on the future frames, the observation clean; the pass the bridge reads and AGRA
aligns) is run with every block's text cross-attention sown (:mod:`agra_jax.models.video_dit`): probabilities
averaged over heads, ``[num_layers, B, N, L]``, each video token's row a distribution over the ``L`` text tokens.
A word's map in layer ``l`` is its column on the observed latent frame's ``gh x gw`` tokens. Against the toy
world's ground truth (the instructed object's and the instructed box's masks on the observed frame, pooled to the
grid as in ``analyze attention``), the **in-mask share** of a word = its map's mass inside the mask over its total
(``chance`` = the mask's fraction of tokens).

Words are the text tokens of ``text.kind=hashed`` (one per lower-cased word, the toy world's tokeniser); other text
tables are labelled by token position. Writes ``text_attention.png`` (rows: sample x {the object's noun, "box"};
columns: the frame with the mask outline, each layer), ``text_attention_maps.npz`` (``maps [B, num_layers, gh, gw,
L]``) and ``text-attention.json``.
"""

from __future__ import annotations

import os
import re

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.diagnostics import metrics
from agra_jax.diagnostics.data import Sample, batch_observation
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import outline, overlay, save_grid, write_json
from agra_jax.models.video_dit import VideoDiT
from agra_jax.models.wam import condition_mask, frame_sigma

F32 = jnp.float32
TARGETS = ("instructed_object", "instructed_box")


def text_attention(passes: Passes, samples: list[Sample], seed: int) -> np.ndarray:
    """``[B, num_layers, T', gh, gw, L]`` text cross-attention of the sigma = 1 pass, seeded future noise."""
    cfg = passes.cfg
    x = passes.inputs(batch_observation(samples))
    _, video_noise = passes.noise(len(samples), seed)
    latents = jnp.concatenate([passes.encode(x["image"]), jnp.asarray(video_noise, F32)], axis=1)

    def sown(params, latents, text):
        b, t = latents.shape[:2]
        cond = condition_mask(cfg, b, t)
        sigma = frame_sigma(cfg, jnp.ones((b,), F32), cond)
        _, inter = VideoDiT(cfg.video).apply(
            {"params": params}, latents, sigma, text, condition_mask=cond, mutable=["intermediates"]
        )
        return inter["intermediates"]["blocks"]["block"]["attn2"]["text_attention"][0]

    att = np.asarray(jax.jit(sown)(passes.policy.params["video_dit"], latents, x["text"]))  # [layers, B, N, L]
    att = att.reshape(*att.shape[:2], *passes.token_grid, att.shape[-1])
    return att.transpose(1, 0, 2, 3, 4, 5)


def token_labels(policy, instruction: str, length: int) -> list[str]:
    """The label of each of the ``length`` text tokens: the instruction's words (``text.kind=hashed``), then
    ``<pad>``; other tables: ``tok<i>``."""
    if policy.config.text.kind != "hashed":
        return [f"tok{i}" for i in range(length)]
    words = re.findall(r"[a-z0-9]+", instruction.lower())
    return words + ["<pad>"] * (length - len(words))


def _find(words: list[str], phrase: tuple[str, ...], last: bool) -> list[int]:
    """Positions of ``phrase`` in ``words`` (its first or last occurrence); [] when absent."""
    n = len(phrase)
    starts = [i for i in range(len(words) - n + 1) if tuple(words[i : i + n]) == tuple(phrase)]
    if not starts:
        return []
    i = starts[-1] if last else starts[0]
    return list(range(i, i + n))


def word_roles(labels: list[str], sample: Sample) -> list[str]:
    """Per token: ``instructed_object`` / ``instructed_box`` for the words naming them (the object's phrase first,
    the box's last, as in "put the red ball in the blue box"), ``other`` or ``pad``."""
    roles = ["pad" if w == "<pad>" else "other" for w in labels]
    if sample.object_words is None:
        return roles
    for target in TARGETS:
        for i in _find(labels, sample.object_words[target], last=target == "instructed_box"):
            roles[i] = target
    return roles


def _shares(maps: np.ndarray, tok_mask: np.ndarray) -> list[list[float]]:
    """``maps [layers, gh, gw, L]`` -> ``[layers][L]``: the in-mask share of each token's map."""
    return [[metrics.attention_in_mask(m[..., i], tok_mask) for i in range(m.shape[-1])] for m in maps]


def _mean_share(per_sample: list[dict], role: str, mask: str, layer: int) -> float | None:
    """Mean over samples (holding such words) of the mean in-mask share of the words of ``role`` in ``mask``."""
    vals = []
    for s in per_sample:
        idx = [i for i, r in enumerate(s["roles"]) if r == role]
        if idx:
            vals.append(np.mean([s["in_mask"][mask][layer][i] for i in idx]))
    return float(np.mean(vals)) if vals else None


def _summary(per_sample: list[dict], num_layers: int) -> dict:
    """Per target mask and layer: the mean in-mask share of the words naming that target, of the words naming the
    other target, of the remaining words; the mask's chance; the layer where the target's own words score highest."""
    out = {}
    for target in TARGETS:
        other = TARGETS[1 - TARGETS.index(target)]
        entry = {
            f"{role}_words": [_mean_share(per_sample, role, target, layer) for layer in range(num_layers)]
            for role in (target, other, "other")
        }
        entry["chance"] = float(np.mean([s["chance"][target] for s in per_sample]))
        own = [v for v in entry[f"{target}_words"] if v is not None]
        entry["best_layer"] = entry[f"{target}_words"].index(max(own)) if own else None
        out[f"in_{target}_mask"] = entry
    return out


def _png_rows(sample: Sample, entry: dict, length: int) -> list[tuple[int, str, np.ndarray | None]]:
    """``(token, label, mask)`` to draw: the object's noun and the box's word (the last word of each phrase), or,
    without toy-world words, the first two tokens."""
    picks = []
    for target in TARGETS:
        idx = [i for i, r in enumerate(entry["roles"]) if r == target]
        if idx:
            mask = None if sample.object_masks is None else sample.object_masks[target][0]
            picks.append((idx[-1], entry["tokens"][idx[-1]], mask))
    return picks or [(i, entry["tokens"][i], None) for i in range(min(2, length))]


def run(passes: Passes, samples: list[Sample], out_dir: str, *, seed: int = 0, mask_threshold: float = 0.0) -> dict:
    att = text_attention(passes, samples, seed)  # [B, layers, T', gh, gw, L]
    obs = att[:, :, 0]  # the observed latent frame: [B, layers, gh, gw, L]
    num_layers, length, grid = att.shape[1], att.shape[-1], passes.token_grid[1:]
    per_sample, rows, titles = [], [], []
    for b, s in enumerate(samples):
        labels = token_labels(passes.policy, s.instruction, length)
        entry = {
            "episode_index": s.episode_index,
            "frame_index": s.frame_index,
            "instruction": s.instruction,
            "tokens": labels,
            "roles": word_roles(labels, s),
        }
        if s.object_masks is not None:
            toks = {t: metrics.token_mask(s.object_masks[t][0], grid, mask_threshold) for t in TARGETS}
            if all(m.any() for m in toks.values()):
                entry["chance"] = {t: float(m.mean()) for t, m in toks.items()}
                entry["in_mask"] = {t: _shares(obs[b], m) for t, m in toks.items()}
        per_sample.append(entry)
        for i, label, mask in _png_rows(s, entry, length) if len(rows) < 8 else ():
            frame = s.image.copy()
            if mask is not None:
                frame[outline(mask)] = (0, 255, 0)
            rows.append([frame] + [overlay(s.image, obs[b, layer, ..., i], mask=mask) for layer in range(num_layers)])
            titles.append(f"ep {s.episode_index}: '{label}' of \"{s.instruction}\"")
    cols = ["frame"] + [f"layer {layer}" for layer in range(num_layers)]
    png = save_grid(os.path.join(out_dir, "text_attention.png"), rows, cols, titles)
    np.savez_compressed(os.path.join(out_dir, "text_attention_maps.npz"), maps=obs)
    scored = [e for e in per_sample if "in_mask" in e]
    report = {
        "command": "text-attention",
        "seed": seed,
        "sigma": 1.0,
        "frame": 0,
        "mask_threshold": mask_threshold,
        "token_grid": list(passes.token_grid),
        "num_layers": num_layers,
        "num_samples": len(samples),
        "num_scored": len(scored),
        "summary": _summary(scored, num_layers) if scored else {},
        "samples": per_sample,
        "png": str(png),
    }
    write_json(os.path.join(out_dir, "text-attention.json"), report)
    return report
