"""``python -m agra_jax.analyze text-attention`` on the demo checkpoint: the video DiT's text cross-attention per
layer, the words' roles, the in-mask shares against the instructed object's / box's ground-truth masks, the files."""

import json

import numpy as np
import pytest

from agra_jax import analyze
from agra_jax.diagnostics import metrics, text_attention
from agra_jax.diagnostics.data import load_samples
from agra_jax.policy import resolve_checkpoint
from tests.helpers import demo_policy


@pytest.fixture(scope="module")
def passes(demo_checkpoint):
    from agra_jax.diagnostics.forward import Passes

    return Passes(demo_policy(demo_checkpoint))


def test_text_attention_command_schema(passes, demo_checkpoint, tmp_path):
    args = analyze.parser().parse_args(
        ["text-attention", f"--checkpoint={demo_checkpoint}", f"--out={tmp_path}", "--samples=3", "--seed=2"]
    )
    rep = analyze.analyze(args, passes)
    assert json.loads((tmp_path / "text-attention.json").read_text()) == json.loads(json.dumps(rep))
    layers, grid = passes.cfg.video.num_layers, passes.token_grid
    assert rep["command"] == "text-attention" and rep["num_layers"] == layers and rep["token_grid"] == list(grid)
    assert rep["num_samples"] == 3 and rep["num_scored"] == 3  # the toy world brings its masks
    maps = np.load(tmp_path / "text_attention_maps.npz")["maps"]
    length = passes.policy.config.text.max_tokens
    assert maps.shape == (3, layers, grid[1], grid[2], length)
    from PIL import Image

    png = np.asarray(Image.open(rep["png"]))
    assert png.ndim == 3 and png.std() > 0
    for s, entry in zip(
        load_samples(passes.policy, resolve_checkpoint(demo_checkpoint), num=3, seed=2), rep["samples"], strict=True
    ):
        words = s.instruction.split()  # "put the red ball in the blue box"
        assert entry["tokens"][: len(words)] == words and set(entry["tokens"][len(words) :]) == {"<pad>"}
        assert entry["roles"][2:4] == ["instructed_object"] * 2 and entry["roles"][6:8] == ["instructed_box"] * 2
        for target in text_attention.TARGETS:
            shares = np.asarray(entry["in_mask"][target])
            assert shares.shape == (layers, length) and np.all((shares >= 0) & (shares <= 1 + 1e-9))
            tok = metrics.token_mask(s.object_masks[target][0], grid[1:])
            assert entry["chance"][target] == pytest.approx(tok.mean())
            b = rep["samples"].index(entry)
            assert shares[3, 3] == pytest.approx(metrics.attention_in_mask(maps[b, 3, ..., 3], tok))
    for target in text_attention.TARGETS:
        summary = rep["summary"][f"in_{target}_mask"]
        assert set(summary) == {f"{r}_words" for r in (*text_attention.TARGETS, "other")} | {"chance", "best_layer"}
        assert all(len(v) == layers for k, v in summary.items() if k.endswith("_words"))
        assert 0 < summary["chance"] < 1 and 0 <= summary["best_layer"] < layers


def test_text_attention_rows_are_distributions_that_depend_on_the_words(passes, demo_checkpoint):
    samples = load_samples(passes.policy, resolve_checkpoint(demo_checkpoint), num=2, seed=0)
    att = text_attention.text_attention(passes, samples, seed=0)  # [B, layers, T', gh, gw, L]
    assert att.shape[:2] == (2, passes.cfg.video.num_layers) and att.shape[2:5] == passes.token_grid
    np.testing.assert_allclose(att.sum(-1), 1.0, rtol=1e-5)
    assert np.abs(att[:, 0] - att[:, -1]).max() > 1e-3  # layers attend differently
    other = [s for s in samples]
    other[0] = type(samples[0])(**{**samples[0].__dict__, "instruction": samples[1].instruction})
    changed = text_attention.text_attention(passes, other, seed=0)
    assert np.abs(changed[0] - att[0]).max() > 1e-4 and np.abs(changed[1] - att[1]).max() < 1e-6
