"""``python -m agra_jax.analyze`` on the demo checkpoint: every command writes its PNG/JSON; the staged
forward reproduces the policy's sampler; user mask files work."""

import json
import os

import numpy as np
import pytest

from agra_jax import analyze
from agra_jax.diagnostics import metrics
from tests.helpers import demo_policy


@pytest.fixture(scope="module")
def passes(demo_checkpoint):
    from agra_jax.diagnostics.forward import Passes

    return Passes(demo_policy(demo_checkpoint))


def _args(command, checkpoint, out, *extra):
    return analyze.parser().parse_args([command, f"--checkpoint={checkpoint}", f"--out={out}", "--samples=2", *extra])


def _check_png(path):
    from PIL import Image

    img = np.asarray(Image.open(path))
    assert img.ndim == 3 and img.shape[2] == 3 and img.std() > 0


def test_staged_forward_matches_policy_sampler(passes, demo_checkpoint):
    from agra_jax.diagnostics.data import load_samples
    from agra_jax.policy import resolve_checkpoint

    policy = passes.policy
    samples = load_samples(policy, resolve_checkpoint(demo_checkpoint), num=2, seed=3)
    obs = {
        "image": np.stack([s.image for s in samples]),
        "state": np.stack([s.state for s in samples]),
        "instruction": [s.instruction for s in samples],
        "embodiment_id": np.asarray([s.embodiment_id for s in samples], np.int32),
    }
    a_noise, v_noise = passes.noise(2, seed=5)
    want = policy.sample_normalized(obs, action_noise=a_noise, video_noise=v_noise)
    x = passes.inputs(obs)
    tokens, _ = passes.tokens(passes.encode(x["image"]), v_noise, x["text"])
    got, att = passes.head(tokens, x["state"], x["embodiment_id"], a_noise)
    err = np.abs(np.asarray(got) - want).max()
    print(f"staged forward vs Policy.sample_normalized: max abs diff {err:.2e}")
    assert err < 1e-5
    att = np.asarray(att)
    assert att.shape == (policy.cfg.action.num_blocks, 2, int(np.prod(passes.token_grid)))
    np.testing.assert_allclose(att.sum(-1), 1.0, rtol=1e-5)  # distributions over the video tokens


def test_attention_command(passes, demo_checkpoint, tmp_path):
    rep = analyze.analyze(_args("attention", demo_checkpoint, tmp_path), passes)
    _check_png(tmp_path / "attention.png")
    on_disk = json.loads((tmp_path / "attention.json").read_text())
    assert on_disk["checkpoint"].endswith(os.path.join("checkpoints", "4"))
    assert rep["num_scored"] == 2  # the toy world brings interaction masks
    for key in ("in_mask_ratio", "centroid_error"):
        per_block = on_disk["summary"][key]["per_block"]
        assert len(per_block) == passes.cfg.action.num_blocks and all(np.isfinite(per_block))
    ratio = on_disk["summary"]["in_mask_ratio"]["mean_over_blocks"]
    assert 0.0 <= ratio <= 1.0
    maps = np.load(tmp_path / "attention_maps.npz")["maps"]
    assert maps.shape == (2, passes.cfg.action.num_blocks, *passes.token_grid)
    # reproducible from the seed
    rep2 = analyze.analyze(_args("attention", demo_checkpoint, tmp_path / "again"), passes)
    assert rep2["summary"] == rep["summary"]


def test_attention_with_user_masks(passes, demo_checkpoint, tmp_path):
    """A user .npz mask per episode replaces the ground truth; the reported ratio is the map's mass on it."""
    from agra_jax.diagnostics.data import load_samples
    from agra_jax.policy import resolve_checkpoint

    h, w = passes.policy.image_size
    samples = load_samples(passes.policy, resolve_checkpoint(demo_checkpoint), num=2, seed=0)
    masks = tmp_path / "masks"
    masks.mkdir()
    box = np.zeros((h, w), np.uint8)
    box[: h // 2, : w // 3] = 1  # top-left block of tokens
    for s in samples:
        np.savez(masks / f"episode_{s.episode_index:06d}.npz", mask=box)
    rep = analyze.analyze(_args("attention", demo_checkpoint, tmp_path / "out", f"--masks={masks}"), passes)
    maps = np.load(tmp_path / "out" / "attention_maps.npz")["maps"]
    spatial = maps[0, 0].sum(0)
    gh, gw = passes.token_grid[1:]
    want = spatial[: gh // 2, : gw // 3].sum() / spatial.sum()
    assert rep["samples"][0]["blocks"][0]["in_mask_ratio"] == pytest.approx(want, rel=1e-6)
    assert rep["samples"][0]["blocks"][0]["chance_ratio"] == pytest.approx((gh // 2) * (gw // 3) / (gh * gw))


def test_intervene_command(passes, demo_checkpoint, tmp_path):
    rep = analyze.analyze(_args("intervene", demo_checkpoint, tmp_path), passes)
    _check_png(tmp_path / "intervene.png")
    table = json.loads((tmp_path / "intervene.json").read_text())["matched_sensitivity_ratio"]
    assert set(table) == {"mean", "zero", "shuffle", "swap"}
    for kind, row in table.items():
        assert np.isfinite(row["R"]) and row["R"] > 0, kind
        assert row["delta_interaction"] >= 0 and row["delta_background"] >= 0
    assert table["zero"]["delta_interaction"] > 0  # zeroing the interaction tokens moves the actions
    heat = rep["heatmaps_minmax"]["mean"][0]
    assert np.asarray(heat).shape == tuple(passes.token_grid[1:])
    assert np.isclose(np.max(heat), 1.0) and np.isclose(np.min(heat), 0.0)
    ratio = metrics.sensitivity_ratio(
        [s["delta"]["mean"]["interaction"] for s in rep["samples"]],
        [s["delta"]["mean"]["background"] for s in rep["samples"]],
    )
    assert ratio == pytest.approx(table["mean"]["R"])


def test_pca_command_cli(demo_checkpoint, tmp_path, monkeypatch):
    """Through the CLI entry point (its checkpoint loading is the cached policy's)."""
    monkeypatch.setattr(analyze, "load_policy", demo_policy)
    rep = analyze.main(["pca", f"--checkpoint={demo_checkpoint}", f"--out={tmp_path}", "--samples=2"])
    _check_png(tmp_path / "pca.png")
    on_disk = json.loads((tmp_path / "pca.json").read_text())
    assert on_disk["target_kind"] == "segmentation"
    assert len(on_disk["explained_variance"]["video"]) == 3
    assert 0.0 <= on_disk["linear_cka_target_video"] <= 1.0 + 1e-9
    assert rep["video_layer"] == on_disk["video_layer"]


def test_future_command(passes, demo_checkpoint, tmp_path):
    import av

    rep = analyze.analyze(_args("future", demo_checkpoint, tmp_path, "--steps=2"), passes)
    _check_png(tmp_path / "future.png")
    with av.open(str(tmp_path / "future.mp4")) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == passes.policy.config.data.num_frames
    h, w = passes.policy.image_size
    assert frames[0].shape == (2 * h, 4 * w, 3)
    mse = rep["latent_mse"]
    assert all(np.isfinite(v) for v in mse.values())
    assert set(rep["pixel_psnr_future"]) == {"vae recon", "one step", "2 steps"}
    assert rep["rows"] == ["ground truth", "vae recon", "one step", "2 steps"]
