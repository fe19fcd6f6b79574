"""AGRA target construction: frame selection, token grid, real-config shapes, exact resize, stop_gradient."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.models.agra_targets import build_agra_targets, latent_frame_indices, video_token_grid
from agra_jax.models.target_encoder_config import dinov2_config, siglip_config
from agra_jax.models.target_encoders import VisionTransformer, abstract_params, init_target_encoder, preprocess
from tests.helpers import rel_err
from tests.torch_helpers import to_numpy

torch = pytest.importorskip("torch")


def test_latent_frame_indices():
    np.testing.assert_array_equal(latent_frame_indices(17), [0, 1, 5, 9, 13])
    np.testing.assert_array_equal(latent_frame_indices(1), [0])
    np.testing.assert_array_equal(latent_frame_indices(93), [0] + [1 + 4 * k for k in range(23)])
    for bad in (0, 16, 18):
        with pytest.raises(ValueError, match="1 \\+ 4k frames"):
            latent_frame_indices(bad)


def test_video_token_grid():
    assert video_token_grid(192, 336) == (12, 21)
    assert video_token_grid(480, 640) == (30, 40)
    with pytest.raises(ValueError, match="multiples of spatial_compression"):
        video_token_grid(190, 336)


@pytest.mark.parametrize(
    "cfg,grid",
    [(dinov2_config("l"), (32, 32)), (siglip_config("siglip-so400m-patch14-384", image_size=(448, 448)), (32, 32))],
    ids=["dinov2-l", "siglip-so400m"],
)
def test_real_config_shapes(cfg, grid):
    """17 frames of 192x336 -> 5 latent frames; DINOv2-L/14 at 448 -> 32x32 patches -> 12x21 tokens."""
    encoder = VisionTransformer(cfg)
    variables = jax.eval_shape(lambda: init_target_encoder(cfg, jax.random.PRNGKey(0))[1])
    frames = jax.ShapeDtypeStruct((10, 448, 448, 3), jnp.float32)
    patches = jax.eval_shape(encoder.apply, variables, frames)
    assert patches.shape == (10, *grid, cfg.hidden_size)
    video = jax.ShapeDtypeStruct((2, 17, 192, 336, 3), jnp.uint8)
    targets = jax.eval_shape(lambda v, x: build_agra_targets(encoder, v, x), variables, video)
    assert targets.shape == (2, 5, 12, 21, cfg.hidden_size) and targets.dtype == jnp.float32


@pytest.fixture(scope="module")
def tiny():
    cfg = dinov2_config(
        "s",
        hidden_size=32,
        num_layers=1,
        num_heads=2,
        mlp_dim=48,
        patch_size=4,
        pos_grid=5,
        image_size=(28, 44),
        dtype="float32",
        param_dtype="float32",
    )
    encoder = VisionTransformer(cfg)
    g = np.random.default_rng(1)  # random weights without compiling an initialiser
    params = jax.tree_util.tree_map(
        lambda s: jnp.asarray(0.2 * g.standard_normal(s.shape), s.dtype), abstract_params(cfg)
    )
    variables = {"params": params}
    video = np.random.default_rng(0).integers(0, 256, (2, 9, 32, 48, 3), dtype=np.uint8)
    return encoder, variables, video


def test_targets_match_manual_construction(tiny):
    """Frames 0, 1, 5 -> encoder -> torch F.interpolate(bilinear, align_corners=False) to the 2x3 grid."""
    encoder, variables, video = tiny
    build = jax.jit(lambda v, x: [build_agra_targets(encoder, v, x, antialias=aa) for aa in (True, False)])
    targets = build(variables, jnp.asarray(video))
    assert targets[0].shape == (2, 3, 2, 3, 32)
    frames = preprocess(jnp.asarray(video[:, [0, 1, 5]].reshape(6, 32, 48, 3)), encoder.cfg)
    tokens = np.array(jax.jit(encoder.apply)(variables, frames))
    assert tokens.shape == (6, 7, 11, 32)
    t = torch.from_numpy(tokens).permute(0, 3, 1, 2)
    for ours, antialias in zip(targets, (True, False), strict=True):
        ref = torch.nn.functional.interpolate(t, size=(2, 3), mode="bilinear", align_corners=False, antialias=antialias)
        assert rel_err(ours, to_numpy(ref.permute(0, 2, 3, 1)).reshape(2, 3, 2, 3, 32)) <= 1e-6, antialias
    assert rel_err(targets[0], targets[1]) > 1e-3  # the antialias choice matters at 7x11 -> 2x3


def test_targets_are_stop_gradient_and_validated(tiny):
    encoder, variables, video = tiny
    loss = lambda v: build_agra_targets(encoder, v, jnp.asarray(video), token_grid=(3, 4)).sum()
    grads = jax.jit(jax.grad(loss))(variables)
    assert all(float(jnp.abs(g).max()) == 0.0 for g in jax.tree_util.tree_leaves(grads))
    with pytest.raises(ValueError, match="uint8"):
        build_agra_targets(encoder, variables, jnp.asarray(video, jnp.float32))
    with pytest.raises(ValueError, match=r"\[B, T, H, W, 3\]"):
        build_agra_targets(encoder, variables, jnp.asarray(video[0]))
    with pytest.raises(ValueError, match="1 \\+ 4k frames"):
        build_agra_targets(encoder, variables, jnp.asarray(video[:, :8]))
    with pytest.raises(ValueError, match="token_grid"):
        build_agra_targets(encoder, variables, jnp.asarray(video), token_grid=(0, 3))
