"""``analyze intervene``: token-level causal interventions on the video hidden states the bridge reads
(paper §3.2, Figure 2 right, Table 1).

Tokens ``[S, N, D]`` (``S`` bridge source layers, ``N = T' gh gw``) are perturbed on a token set ``sel`` in
every source layer at once; set members only take values from their own latent frame:

* ``mean`` -- replaced by the frame's mean token;      * ``zero`` -- set to 0;
* ``shuffle`` -- permuted among the set's positions;   * ``swap`` -- replaced by tokens drawn from the
  frame's complement of the set (swap with complement).

Deviation = Euclidean norm of the change of the normalised action chunk (the embodiment's dims), with the
same noise. Heatmaps: every token of the last latent frame alone (``shuffle``: its 3x3 neighbourhood),
min-max normalised. **Matched Sensitivity Ratio** ``R = Delta(I) / Delta(B)``: ``I`` the interaction tokens
(each latent frame's mask), ``B`` a background set of the same size per frame drawn outside it; ``R`` is
the ratio of the mean deviations over samples (:func:`metrics.sensitivity_ratio`).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.diagnostics import metrics
from agra_jax.diagnostics.data import Sample, batch_observation
from agra_jax.diagnostics.forward import Passes
from agra_jax.diagnostics.render import heat, overlay, save_grid, upsample, write_json

KINDS = ("mean", "zero", "shuffle", "swap")


@functools.partial(jax.jit, static_argnums=(3, 4))
def perturb(tokens: jax.Array, sel: jax.Array, src: jax.Array, kind: str, frames: int) -> jax.Array:
    """``tokens [S, N, D]``, ``sel bool [P, N]``, ``src int [P, N]`` -> ``[S, P, N, D]`` (see the module docstring);
    ``src`` gives, for ``shuffle``/``swap``, the token each set member takes its value from."""
    s, n, d = tokens.shape
    base = jnp.broadcast_to(tokens[:, None], (s, sel.shape[0], n, d))
    if kind == "zero":
        fill = jnp.zeros_like(base)
    elif kind == "mean":
        frame_mean = tokens.reshape(s, frames, n // frames, d).mean(axis=2, keepdims=True)
        fill = jnp.broadcast_to(frame_mean, (s, frames, n // frames, d)).reshape(s, 1, n, d)
        fill = jnp.broadcast_to(fill, base.shape)
    elif kind in ("shuffle", "swap"):
        fill = jnp.take(tokens, src, axis=1)  # [S, P, N, D]
    else:
        raise ValueError(f"intervention {kind!r} unknown; choose one of {KINDS}")
    return jnp.where(sel[None, :, :, None], fill, base)


def sources(sel: np.ndarray, kind: str, frames: int, rng: np.random.Generator) -> np.ndarray:
    """``src [P, N]`` for token sets ``sel bool [P, N]``: identity outside the set; a within-set permutation
    (``shuffle``) or draws from the frame's complement (``swap``, without replacement when possible)."""
    p, n = sel.shape
    g = n // frames
    src = np.broadcast_to(np.arange(n), (p, n)).copy()
    if kind not in ("shuffle", "swap"):
        return src
    for row in range(p):
        for t in range(frames):
            frame = np.arange(t * g, (t + 1) * g)
            members = frame[sel[row, frame]]
            if not len(members):
                continue
            if kind == "shuffle":
                src[row, members] = rng.permutation(members)
            else:
                rest = frame[~sel[row, frame]]
                if len(rest):
                    src[row, members] = rng.choice(rest, size=len(members), replace=len(rest) < len(members))
    return src


def deviations(
    action_fn: Callable[[jax.Array], jax.Array],
    tokens: jax.Array,
    sel: np.ndarray,
    kind: str,
    frames: int,
    rng: np.random.Generator,
    chunk: int = 32,
) -> np.ndarray:
    """``||action_fn(perturbed) - action_fn(clean)||`` per token set; ``action_fn([S, P, N, D]) -> [P, ...]``."""
    tokens = jnp.asarray(tokens)
    clean = np.asarray(action_fn(tokens[:, None]))[0]
    src = sources(sel, kind, frames, rng)
    out = []
    for start in range(0, len(sel), chunk):
        part, part_src = sel[start : start + chunk], src[start : start + chunk]
        real = len(part)
        if real < chunk and len(sel) > chunk:  # pad the last chunk: one compiled shape
            part = np.concatenate([part, np.zeros((chunk - real, part.shape[1]), bool)])
            part_src = np.concatenate(
                [part_src, np.broadcast_to(np.arange(part.shape[1]), (chunk - real, part.shape[1]))]
            )
        acts = np.asarray(action_fn(perturb(tokens, jnp.asarray(part), jnp.asarray(part_src), kind, frames)))[:real]
        out.append(np.linalg.norm((acts - clean[None]).reshape(real, -1), axis=1))
    return np.concatenate(out)


def heatmap_sets(grid: tuple[int, int, int], kind: str) -> np.ndarray:
    """One set per token of the last latent frame: bool ``[gh gw, N]`` (``shuffle``: the 3x3 neighbourhood)."""
    t, gh, gw = grid
    sets = np.zeros((gh * gw, t, gh, gw), bool)
    r = 1 if kind == "shuffle" else 0
    for i in range(gh):
        for j in range(gw):
            sets[i * gw + j, t - 1, max(0, i - r) : i + r + 1, max(0, j - r) : j + r + 1] = True
    return sets.reshape(gh * gw, -1)


def _policy_action_fn(passes: Passes, x: dict, b: int, action_noise: np.ndarray):
    da = passes.policy.embodiments[int(x["embodiment_id"][b])].action_dim

    def fn(toks):
        p = toks.shape[1]
        rep = lambda a: jnp.broadcast_to(jnp.asarray(a[b : b + 1]), (p, *np.shape(a)[1:]))  # noqa: E731
        acts, _ = passes.head(toks, rep(x["state"]), rep(x["embodiment_id"]), rep(action_noise))
        return acts[..., :da]

    return fn


def run(
    passes: Passes,
    samples: list[Sample],
    out_dir: str,
    *,
    seed: int = 0,
    kinds=KINDS,
    mask_threshold: float = 0.0,
    chunk: int = 32,
) -> dict:
    bad = [k for k in kinds if k not in KINDS]
    if bad:
        raise ValueError(f"interventions {bad} unknown; choose from {KINDS}")
    rng = np.random.default_rng(seed)
    grid = passes.token_grid
    x = passes.inputs(batch_observation(samples))
    action_noise, video_noise = passes.noise(len(samples), seed)
    tokens, _ = passes.tokens(passes.encode(x["image"]), video_noise, x["text"])
    heat_raw = {k: [] for k in kinds}
    delta = {k: {"interaction": [], "background": []} for k in kinds}
    per_sample = []
    for b, s in enumerate(samples):
        fn = _policy_action_fn(passes, x, b, action_noise)
        entry = {"episode_index": s.episode_index, "frame_index": s.frame_index, "instruction": s.instruction}
        sets_i = sets_b = None
        if s.masks is not None:
            tok = metrics.token_mask(s.masks, grid[1:], mask_threshold)  # [T', gh, gw]
            back = metrics.matched_background(tok, rng)
            if tok.any() and back.any():
                sets_i, sets_b = tok.reshape(1, -1), back.reshape(1, -1)
                entry["interaction_tokens"], entry["background_tokens"] = int(tok.sum()), int(back.sum())
        for k in kinds:
            dev = deviations(fn, tokens[:, b], heatmap_sets(grid, k), k, grid[0], rng, chunk)
            heat_raw[k].append(dev.reshape(grid[1:]))
            if sets_i is not None:
                d = deviations(fn, tokens[:, b], np.concatenate([sets_i, sets_b]), k, grid[0], rng, chunk)
                delta[k]["interaction"].append(float(d[0]))
                delta[k]["background"].append(float(d[1]))
                entry.setdefault("delta", {})[k] = {"interaction": float(d[0]), "background": float(d[1])}
        per_sample.append(entry)
    table = {
        k: {
            "R": metrics.sensitivity_ratio(v["interaction"], v["background"]),
            "delta_interaction": float(np.mean(v["interaction"])),
            "delta_background": float(np.mean(v["background"])),
        }
        for k, v in delta.items()
        if v["interaction"]
    }
    rows, titles = [], []
    for b, s in enumerate(samples):
        mask = None if s.masks is None else s.masks[-1]
        row = [s.image]
        for k in kinds:
            row.append(overlay(s.image, heat_raw[k][b], mask=mask))
        row.append(heat(upsample(metrics.min_max(heat_raw[kinds[0]][b]), s.image.shape[:2], smooth=False)))
        rows.append(row)
        titles.append(f"ep {s.episode_index} t={s.frame_index}: {s.instruction}")
    png = save_grid(os.path.join(out_dir, "intervene.png"), rows, ["frame", *kinds, f"{kinds[0]} (tokens)"], titles)
    np.savez_compressed(
        os.path.join(out_dir, "intervene_heatmaps.npz"), **{k: np.stack(v) for k, v in heat_raw.items()}
    )
    report = {
        "command": "intervene",
        "seed": seed,
        "kinds": list(kinds),
        "token_grid": list(grid),
        "mask_threshold": mask_threshold,
        "matched_sensitivity_ratio": table,
        "heatmaps_minmax": {k: [metrics.min_max(h).tolist() for h in v] for k, v in heat_raw.items()},
        "samples": per_sample,
        "png": str(png),
    }
    write_json(os.path.join(out_dir, "intervene.json"), report)
    return report
