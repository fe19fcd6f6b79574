"""Diagnostic metrics against hand-computed cases (no model needed)."""

import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.diagnostics import metrics
from agra_jax.diagnostics.intervene import deviations, heatmap_sets, perturb, sources


def _mask(h=12, w=18, box=(3, 6, 6, 12)):
    m = np.zeros((h, w), bool)
    y0, y1, x0, x1 = box
    m[y0:y1, x0:x1] = True
    return m


def test_token_mask_and_center():
    m = _mask()  # 12x18 pixels on a 4x6 grid: 3x3-pixel blocks; box rows 3..5, cols 6..11 -> tokens (1, 2..3)
    tok = metrics.token_mask(m, (4, 6))
    assert tok.sum() == 2 and tok[1, 2] and tok[1, 3]
    # pixel centroid y = 4, x = 8.5 -> grid ((4.5) * 4/12 - 0.5, (9) * 6/18 - 0.5) = (1.0, 2.5)
    np.testing.assert_allclose(metrics.mask_center(m, (4, 6)), [1.0, 2.5])
    with pytest.raises(ValueError, match="multiple"):
        metrics.token_mask(np.zeros((10, 18), bool), (4, 6))


def test_map_concentrated_in_mask_gives_ratio_one_and_zero_centroid_error():
    m = _mask()
    att = np.zeros((4, 6))
    att[1, 2] = att[1, 3] = 0.5  # all mass on the two mask tokens, centred at (1, 2.5)
    tok = metrics.token_mask(m, (4, 6))
    assert metrics.attention_in_mask(att, tok) == pytest.approx(1.0)
    assert metrics.centroid_error(att, m) == pytest.approx(0.0, abs=1e-12)


def test_uniform_and_offset_maps():
    m = _mask()
    tok = metrics.token_mask(m, (4, 6))
    uniform = np.ones((4, 6))
    assert metrics.attention_in_mask(uniform, tok) == pytest.approx(2 / 24)  # chance level
    # uniform centroid (1.5, 2.5) vs mask centre (1.0, 2.5): error 0.5
    assert metrics.centroid_error(uniform, m) == pytest.approx(0.5)
    corner = np.zeros((4, 6))
    corner[3, 0] = 1.0
    assert metrics.attention_in_mask(corner, tok) == 0.0
    assert metrics.centroid_error(corner, m) == pytest.approx(np.hypot(2.0, 2.5))


def test_matched_background_is_disjoint_and_same_size():
    rng = np.random.default_rng(0)
    tok = np.zeros((3, 4, 6), bool)
    tok[0, 1, 1:3] = True
    tok[2, :2, :3] = True
    back = metrics.matched_background(tok, rng)
    assert not (back & tok).any()
    np.testing.assert_array_equal(back.sum(axis=(1, 2)), tok.sum(axis=(1, 2)))


def test_sensitivity_ratio_cases():
    assert metrics.sensitivity_ratio([0.0, 0.0], [0.0, 0.0]) == pytest.approx(1.0)  # ignored tokens
    assert metrics.sensitivity_ratio([2.0, 4.0], [1.0, 1.0]) == pytest.approx(3.0)


def test_perturb_kinds():
    g = np.random.default_rng(1)
    tokens = jnp.asarray(g.standard_normal((2, 2 * 3, 4)), jnp.float32)  # S=2, T'=2 frames of 3 tokens
    sel = np.zeros((1, 6), bool)
    sel[0, [3, 5]] = True  # two tokens of frame 1
    out = np.asarray(perturb(tokens, jnp.asarray(sel), jnp.asarray(sources(sel, "zero", 2, g)), "zero", 2))[:, 0]
    assert np.all(out[:, [3, 5]] == 0) and np.allclose(out[:, [0, 1, 2, 4]], np.asarray(tokens)[:, [0, 1, 2, 4]])
    out = np.asarray(perturb(tokens, jnp.asarray(sel), jnp.asarray(sources(sel, "mean", 2, g)), "mean", 2))[:, 0]
    np.testing.assert_allclose(out[:, 3], np.asarray(tokens)[:, 3:].mean(1), rtol=1e-6)
    src = sources(sel, "swap", 2, g)
    assert set(src[0, [3, 5]].tolist()) == {4}  # the frame's only complement token
    src = sources(sel, "shuffle", 2, g)
    assert sorted(src[0, [3, 5]].tolist()) == [3, 5]
    assert src[0, 0] == 0 and src[0, 4] == 4
    sets = heatmap_sets((2, 4, 6), "mean")
    assert sets.shape == (24, 48) and sets.sum() == 24 and not sets[:, :24].any()
    assert heatmap_sets((2, 4, 6), "shuffle")[0].sum() == 4  # corner 3x3 neighbourhood clipped to 2x2


def _readout(weights):
    """A linear-tanh action model over tokens [S, P, N, D] with per-position weights [N]."""
    proj = np.random.default_rng(7).standard_normal((8, 5)).astype(np.float32)

    def fn(toks):
        return jnp.einsum("n,spnd,de->pe", jnp.asarray(weights, jnp.float32), jnp.tanh(toks), proj)

    return fn


@pytest.mark.parametrize("kind", ["mean", "zero", "shuffle", "swap"])
def test_matched_ratio_on_models_that_ignore_or_read_the_mask(kind):
    grid = (2, 4, 6)
    n = int(np.prod(grid))
    rng = np.random.default_rng(0)
    ignore = lambda toks: jnp.zeros((toks.shape[1], 5))  # noqa: E731
    symmetric = _readout(np.ones(n))  # every position weighs the same: no preference for the mask
    di = {"ignore": [], "symmetric": [], "reader": []}
    db = {"ignore": [], "symmetric": [], "reader": []}
    for _ in range(60):
        tok = np.zeros(grid, bool)
        i, j = rng.integers(0, 3), rng.integers(0, 4)
        tok[:, i : i + 2, j : j + 3] = True  # a 2x3 interaction region in every frame
        back = metrics.matched_background(tok, rng)
        sets = np.stack([tok.reshape(-1), back.reshape(-1)])
        tokens = jnp.asarray(rng.standard_normal((2, n, 8)), jnp.float32)
        reader = _readout(tok.reshape(-1) * rng.uniform(0.5, 1.5, n))  # reads only the mask tokens
        for name, fn in (("ignore", ignore), ("symmetric", symmetric), ("reader", reader)):
            d = deviations(fn, tokens, sets, kind, grid[0], rng)
            di[name].append(d[0])
            db[name].append(d[1])
    assert metrics.sensitivity_ratio(di["ignore"], db["ignore"]) == pytest.approx(1.0)
    if kind == "shuffle":  # a position-symmetric model is invariant to permutations within a set
        assert max(di["symmetric"]) < 1e-4 and max(db["symmetric"]) < 1e-4
    else:
        assert 0.8 < metrics.sensitivity_ratio(di["symmetric"], db["symmetric"]) < 1.25
        assert max(db["reader"]) < 1e-4 and metrics.sensitivity_ratio(di["reader"], db["reader"]) > 100
    if kind == "shuffle":
        assert metrics.sensitivity_ratio(di["reader"], db["reader"]) > 100  # positions differ in weight


def test_pca_rgb_and_cka():
    g = np.random.default_rng(0)
    base = g.standard_normal((2, 3, 4, 5))
    rgb, var = metrics.pca_rgb(list(base))
    assert rgb[0].shape == (3, 4, 3) and rgb[0].min() >= 0 and rgb[0].max() <= 1
    assert np.all(np.diff(var) <= 1e-12) and var.sum() <= 1 + 1e-9
    x = base.reshape(-1, 5)
    q, _ = np.linalg.qr(g.standard_normal((5, 5)))
    assert metrics.linear_cka(x, x @ q * 3.0) == pytest.approx(1.0)  # rotation + scale invariant
    assert metrics.linear_cka(x, g.standard_normal((len(x), 5))) < 0.5
