"""Exact PyTorch ``F.interpolate`` kernels as separable weight matrices (``align_corners=False``).

``resize_matrix(n_in, n_out, method, antialias, scale)`` returns the ``[n_out, n_in]`` matrix ``W``
with ``interpolate(x)[i] = sum_j W[i, j] x[j]`` along one axis; 2-D resizes apply one matrix per
axis (:func:`resize_2d`). This reproduces torch rather than ``jax.image.resize``, whose cubic kernel
(Keys ``A = -0.5``) differs from torch's non-antialiased bicubic (``A = -0.75``, clamped borders).

- ``antialias=False`` (``upsample_bicubic2d`` / ``upsample_bilinear2d``): source coordinate
  ``x = s (i + 0.5) - 0.5``; bicubic uses taps ``floor(x) - 1 .. floor(x) + 2`` clamped to the
  border, bilinear clamps ``x >= 0`` and uses two taps.
- ``antialias=True`` (``_upsample_bicubic2d_aa`` / ``_upsample_bilinear2d_aa``, PIL-style): filter
  centre ``s (i + 0.5)``, support ``2 max(s, 1)`` (cubic, ``A = -0.5``) or ``max(s, 1)``
  (linear), taps truncated at the borders and renormalised.

Weights are computed in float32 arithmetic as torch's CPU kernels do for float32 input (this matches
torch's float32 matrices to <= 6e-7; in float64 ours would differ from them by up to 3e-6).

``scale`` is torch's coordinate scale ``s``: ``n_in / n_out`` for ``size=``; ``1 / scale_factor``
when ``F.interpolate`` is called with ``scale_factor=`` (as the official DINOv2 +0.1 offset does).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

METHODS = ("cubic", "linear")


def _cubic_coeffs(t: np.float32, a: float) -> list[float]:
    """torch ``get_cubic_upsample_coefficients``: weights of taps -1, 0, +1, +2 at fraction ``t``."""
    a = np.float32(a)
    one = np.float32(1.0)

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    return [far(t + one), near(t), near(one - t), far(np.float32(2.0) - t)]


def _aa_filter(x: np.float32, method: str) -> np.float32:
    x = abs(x)
    one = np.float32(1.0)
    if method == "linear":
        return one - x if x < one else np.float32(0.0)
    a = np.float32(-0.5)  # PIL-compatible Keys kernel used by torch's antialiased bicubic
    if x < one:
        return ((a + 2) * x - (a + 3)) * x * x + 1
    if x < 2:
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.float32(0.0)


@functools.lru_cache(maxsize=256)
def resize_matrix(
    n_in: int, n_out: int, method: str = "cubic", antialias: bool = False, scale: float | None = None
) -> np.ndarray:
    """``[n_out, n_in]`` float32 matrix of torch ``F.interpolate(mode=bicubic|bilinear)`` on one axis."""
    if method not in METHODS:
        raise ValueError(f"resize method {method!r}: choose one of {METHODS}")
    if n_in <= 0 or n_out <= 0:
        raise ValueError(f"resize sizes must be positive, got {n_in} -> {n_out}")
    s = float(n_in) / n_out if scale is None else float(scale)
    w = np.zeros((n_out, n_in), np.float64)
    if not antialias:
        s32 = np.float32(s)
        for i in range(n_out):
            src = s32 * (np.float32(i) + np.float32(0.5)) - np.float32(0.5)
            if method == "cubic":
                x0 = math.floor(src)
                coeffs = _cubic_coeffs(np.float32(src - np.float32(x0)), -0.75)
                for k, c in zip(range(x0 - 1, x0 + 3), coeffs, strict=True):
                    w[i, min(max(k, 0), n_in - 1)] += c
            else:
                src = max(src, np.float32(0.0))
                x0 = int(src)
                x1 = x0 + (1 if x0 < n_in - 1 else 0)
                lam = np.float32(src - np.float32(x0))
                w[i, x0] += 1.0 - lam
                w[i, x1] += lam
        return w.astype(np.float32)
    f32 = np.float32  # the antialiased kernel computes in the input's precision (float32)
    s32 = f32(s)
    interp = 4 if method == "cubic" else 2
    support = f32(interp * 0.5) * s32 if s32 >= 1 else f32(interp * 0.5)
    invscale = f32(1.0) / s32 if s32 >= 1 else f32(1.0)
    for i in range(n_out):
        center = s32 * (f32(i) + f32(0.5))
        xmin = max(int(center - support + f32(0.5)), 0)
        xmax = min(int(center + support + f32(0.5)), n_in)
        taps = [_aa_filter((f32(j) - center + f32(0.5)) * invscale, method) for j in range(xmin, xmax)]
        total = f32(0.0)
        for tap in taps:
            total = f32(total + tap)
        w[i, xmin:xmax] = [f32(tap / total) if total != 0 else tap for tap in taps]
    return w.astype(np.float32)


def resize_2d(
    x: jax.Array,
    out_hw: tuple[int, int],
    *,
    method: str = "cubic",
    antialias: bool = False,
    scales: tuple[float | None, float | None] = (None, None),
    axes: tuple[int, int] = (-3, -2),
) -> jax.Array:
    """Resize the two spatial ``axes`` of ``x`` (channels-last, e.g. ``[..., H, W, C]``) in float32.

    Returns float32. ``scales``: torch coordinate scales per axis (see module docstring).
    """
    ax_h, ax_w = (a % x.ndim for a in axes)
    wh = resize_matrix(x.shape[ax_h], out_hw[0], method, antialias, scales[0])
    ww = resize_matrix(x.shape[ax_w], out_hw[1], method, antialias, scales[1])
    x = x.astype(jnp.float32)
    hi = jax.lax.Precision.HIGHEST
    x = jnp.moveaxis(jnp.tensordot(jnp.asarray(wh), x, axes=([1], [ax_h]), precision=hi), 0, ax_h)
    return jnp.moveaxis(jnp.tensordot(jnp.asarray(ww), x, axes=([1], [ax_w]), precision=hi), 0, ax_w)


# Position-embedding resize rules (the rule follows where the weights came from).
POS_RESIZE_RULES = ("offset", "antialias", "size")


def resize_pos_grid(grid: jax.Array, out_hw: tuple[int, int], rule: str, offset: float = 0.1) -> jax.Array:
    """Resize a ``[M, M, D]`` position-embedding grid to ``[h, w, D]`` (float32) like the source model.

    - ``"offset"``: official plain DINOv2 (``interpolate_offset=0.1``, no antialias):
      ``F.interpolate(bicubic, scale_factor=((h + 0.1) / M, (w + 0.1) / M))``.
    - ``"antialias"``: official register models and HF ``Dinov2WithRegistersModel``:
      ``F.interpolate(bicubic, size=(h, w), antialias=True)``.
    - ``"size"``: HF ``Dinov2Model`` and ``SiglipVisionModel``: ``F.interpolate(bicubic, size=(h, w))``.

    All three keep the grid unchanged when ``(h, w) == (M, M)`` (the sources skip interpolation then).
    """
    if rule not in POS_RESIZE_RULES:
        raise ValueError(f"position-embedding resize rule {rule!r}: choose one of {POS_RESIZE_RULES}")
    m_h, m_w = grid.shape[0], grid.shape[1]
    h, w = out_hw
    if (h, w) == (m_h, m_w):
        return grid.astype(jnp.float32)
    if rule == "offset":
        sf = (float(h + offset) / m_h, float(w + offset) / m_w)
        got = (math.floor(m_h * sf[0]), math.floor(m_w * sf[1]))
        if got != (h, w):
            raise ValueError(f"offset resize of a {m_h}x{m_w} grid gives {got}, not the requested {(h, w)}")
        return resize_2d(grid, (h, w), method="cubic", antialias=False, scales=(1.0 / sf[0], 1.0 / sf[1]))
    return resize_2d(grid, (h, w), method="cubic", antialias=rule == "antialias")
