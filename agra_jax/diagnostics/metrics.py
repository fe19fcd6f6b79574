"""Diagnostic metrics on the video token grid (pure numpy; hand-checkable).

Grid coordinates: token ``(i, j)`` of a ``gh x gw`` grid has its centre at ``(i, j)``; pixel ``(y, x)`` of an
``H x W`` image maps to ``((y + 0.5) gh / H - 0.5, (x + 0.5) gw / W - 0.5)``, so the centre of the mask
and the centroid of an attention map are in the same units ("grid units", one token = 1).
"""

from __future__ import annotations

import numpy as np

EPS = 1e-12


def token_mask(pixel_mask: np.ndarray, grid: tuple[int, int], threshold: float = 0.0) -> np.ndarray:
    """bool ``[..., H, W]`` -> bool ``[..., gh, gw]``: tokens whose pixel block has mask fraction > ``threshold``.

    ``H, W`` must be multiples of the grid (resize the mask to the model's image size first)."""
    m = np.asarray(pixel_mask, np.float64)
    h, w = m.shape[-2:]
    gh, gw = grid
    if h % gh or w % gw:
        raise ValueError(f"mask {h}x{w} is not a multiple of the token grid {gh}x{gw}")
    frac = m.reshape(*m.shape[:-2], gh, h // gh, gw, w // gw).mean(axis=(-3, -1))
    return frac > threshold


def mask_center(pixel_mask: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Centre of mass of a bool mask ``[H, W]`` in grid units ``(y, x)``; raises on an empty mask."""
    m = np.asarray(pixel_mask, bool)
    if not m.any():
        raise ValueError("mask_center: empty mask")
    ys, xs = np.nonzero(m)
    h, w = m.shape
    return np.asarray([(ys.mean() + 0.5) * grid[0] / h - 0.5, (xs.mean() + 0.5) * grid[1] / w - 0.5])


def attention_centroid(att: np.ndarray) -> np.ndarray:
    """Centroid ``(y, x)`` of a non-negative map ``[gh, gw]`` in grid units."""
    a = np.asarray(att, np.float64)
    total = a.sum()
    if total <= 0:
        raise ValueError("attention_centroid: the map has no mass")
    ii, jj = np.meshgrid(np.arange(a.shape[0]), np.arange(a.shape[1]), indexing="ij")
    return np.asarray([(a * ii).sum() / total, (a * jj).sum() / total])


def attention_in_mask(att: np.ndarray, tok_mask: np.ndarray) -> float:
    """Attention-in-Mask ratio: the fraction of the map's mass on tokens inside the mask (higher is better)."""
    a = np.asarray(att, np.float64)
    return float((a * np.asarray(tok_mask, bool)).sum() / max(a.sum(), EPS))


def centroid_error(att: np.ndarray, pixel_mask: np.ndarray) -> float:
    """Distance between the map's centroid and the mask's centre, in grid units (lower is better)."""
    return float(np.linalg.norm(attention_centroid(att) - mask_center(pixel_mask, np.shape(att))))


def min_max(x: np.ndarray) -> np.ndarray:
    """``(x - min) / (max - min)``; a constant map becomes zeros."""
    x = np.asarray(x, np.float64)
    span = x.max() - x.min()
    return np.zeros_like(x) if span <= 0 else (x - x.min()) / span


def matched_background(tok_mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A background token set matched to ``tok_mask`` ``[T, gh, gw]``: per latent frame, as many tokens as the
    mask has there, drawn uniformly without replacement from outside it (all of them if fewer remain)."""
    m = np.asarray(tok_mask, bool)
    out = np.zeros_like(m)
    for t in range(m.shape[0]):
        inside, outside = np.flatnonzero(m[t]), np.flatnonzero(~m[t])
        pick = rng.choice(outside, size=min(len(inside), len(outside)), replace=False)
        out[t].flat[pick] = True
    return out


def sensitivity_ratio(delta_interaction, delta_background) -> float:
    """Matched Sensitivity Ratio ``R = Delta(I) / Delta(B)`` over samples: ratio of the mean deviations.
    Both zero (the model ignores the tokens) gives exactly 1."""
    di = float(np.mean(delta_interaction))
    db = float(np.mean(delta_background))
    return (di + EPS) / (db + EPS)


def pca_rgb(features: list[np.ndarray], k: int = 3) -> tuple[list[np.ndarray], np.ndarray]:
    """Joint PCA over samples: ``[gh, gw, D]`` maps -> their first ``k`` components scaled to [0, 1]
    (per component, 1st..99th percentile over all samples) and the explained-variance ratios ``[k]``."""
    x = np.concatenate([f.reshape(-1, f.shape[-1]) for f in features]).astype(np.float64)
    x = x - x.mean(axis=0)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    k_eff = min(k, vt.shape[0])
    proj = x @ vt[:k_eff].T
    if k_eff < k:
        proj = np.concatenate([proj, np.zeros((len(proj), k - k_eff))], axis=1)
    lo, hi = np.percentile(proj, 1, axis=0), np.percentile(proj, 99, axis=0)
    proj = np.clip((proj - lo) / np.maximum(hi - lo, EPS), 0.0, 1.0)
    var = s**2 / max((s**2).sum(), EPS)
    ratios = np.zeros(k)
    ratios[:k_eff] = var[:k_eff]
    out, start = [], 0
    for f in features:
        n = int(np.prod(f.shape[:-1]))
        out.append(proj[start : start + n].reshape(*f.shape[:-1], k))
        start += n
    return out, ratios


def linear_cka(x: np.ndarray, y: np.ndarray) -> float:
    """Linear CKA between two feature sets with the same rows ``[N, Dx]``, ``[N, Dy]`` (1 = same geometry)."""
    x = np.asarray(x, np.float64) - np.mean(x, axis=0)
    y = np.asarray(y, np.float64) - np.mean(y, axis=0)
    cross = np.linalg.norm(x.T @ y) ** 2
    return float(cross / max(np.linalg.norm(x.T @ x) * np.linalg.norm(y.T @ y), EPS))
