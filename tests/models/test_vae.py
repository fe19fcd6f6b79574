"""Wan2.1 VAE: parity with diffusers AutoencoderKLWan (diffusers and original key formats), full-size
parameter count, frame-count rules, normalisation, strict loading and config validation."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.convert import load_torch
from agra_jax.convert.keymaps import KeyMapError
from agra_jax.convert.wan_vae import table
from agra_jax.models.vae import (
    LATENTS_MEAN,
    LATENTS_STD,
    WanVAE,
    abstract_params,
    count_params,
    denormalize,
    normalize,
    vae_config,
)
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

# Reduced width, same block structure as Wan2.1 (4 stages, 2 res blocks, temporal x4, spatial x8).
TINY = dict(base_dim=16, z_dim=16, dim_mult=[1, 2, 4, 4], num_res_blocks=2, temperal_downsample=[False, True, True])
FP32 = dict(param_dtype="float32", dtype="float32")
FRAMES, HEIGHT, WIDTH = 17, 40, 56


def _torch_encode(model, video: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        mean = model.encode(torch.from_numpy(video).permute(0, 4, 1, 2, 3)).latent_dist.mean
    return to_numpy(mean.permute(0, 2, 3, 4, 1))


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    model = diffusers.AutoencoderKLWan(**TINY).eval()
    randomize_(model, seed=2)
    path = tmp_path_factory.mktemp("wan_vae")
    model.save_pretrained(path)
    g = np.random.default_rng(0)
    video = np.tanh(g.standard_normal((1, FRAMES, HEIGHT, WIDTH, 3))).astype(np.float32)
    latents = g.standard_normal((1, 5, HEIGHT // 8, WIDTH // 8, 16)).astype(np.float32)
    with torch.no_grad():
        decoded = model.decode(torch.from_numpy(latents).permute(0, 4, 1, 2, 3)).sample
    ref = dict(mean=_torch_encode(model, video), decoded=to_numpy(decoded.permute(0, 2, 3, 4, 1)))
    return model, str(path), video, latents, ref


@functools.partial(jax.jit, static_argnums=(0, 3))
def _apply(module, variables, x, method):
    return module.apply(variables, x, method=method)


def _check(module, variables, video, latents, ref):
    mean = _apply(module, variables, video, "encode")
    decoded = _apply(module, variables, latents, "decode")
    assert mean.shape == (1, 5, HEIGHT // 8, WIDTH // 8, 16) == ref["mean"].shape
    assert decoded.shape == (1, 17, HEIGHT, WIDTH, 3) == ref["decoded"].shape
    assert mean.dtype == decoded.dtype == jnp.float32
    enc_err, dec_err = rel_err(mean, ref["mean"]), rel_err(decoded, ref["decoded"])
    assert enc_err <= 1e-5, enc_err
    assert dec_err <= 1e-4, dec_err
    assert float(jnp.max(jnp.abs(decoded))) <= 1.0
    return enc_err, dec_err


def test_parity_with_diffusers(reference):
    model, path, video, latents, ref = reference
    # the comparison is not dominated by clamping: most decoded values are strictly inside (-1, 1)
    assert np.mean(np.abs(ref["decoded"]) < 1.0) > 0.5
    module, variables = load_torch("wan_vae", path, **FP32)
    assert module.cfg == vae_config("tiny", **FP32)
    _check(module, variables, video, latents, ref)


def test_micro_parity_with_diffusers(reference, tmp_path):
    """The demo's ``micro`` widths (4-16 channels) run the space-to-depth and folded-tap convolutions."""
    _, _, video, latents, _ = reference
    model = diffusers.AutoencoderKLWan(**{**TINY, "base_dim": 4}).eval()
    randomize_(model, seed=3)
    model.save_pretrained(tmp_path)
    module, variables = load_torch("wan_vae", str(tmp_path), **FP32)
    assert module.cfg == vae_config("micro", **FP32)
    with torch.no_grad():
        decoded = model.decode(torch.from_numpy(latents).permute(0, 4, 1, 2, 3)).sample
    ref = dict(mean=_torch_encode(model, video), decoded=to_numpy(decoded.permute(0, 2, 3, 4, 1)))
    _check(module, variables, video, latents, ref)


@pytest.mark.parametrize(
    "c_in,c_out,kernel,width",
    [
        (3, 4, (3, 3, 3), 12),
        (4, 4, (3, 3, 3), 10),
        (4, 3, (1, 3, 3), 10),
        (8, 8, (3, 3, 3), 12),
        (16, 16, (3, 3, 3), 8),
        (4, 4, (3, 3, 3), 7),
        (4, 8, (3, 1, 1), 6),
        (24, 3, (3, 3, 3), 10),
        (64, 3, (1, 3, 3), 10),
    ],
)
def test_conv3d_formulations_match_a_3d_convolution(c_in, c_out, kernel, width):
    """Every shape class of ``Conv3d`` (folded taps, space-to-depth, per-tap sum, odd width) equals lax's 3-D conv."""
    from agra_jax.models.vae_blocks import causal_conv3d

    conv = causal_conv3d(c_out, kernel, dtype=jnp.float32, param_dtype=jnp.float32)
    x = jax.random.normal(jax.random.PRNGKey(0), (2, 5, 6, width, c_in))
    variables = conv.init(jax.random.PRNGKey(1), x)
    kt, kh, kw = kernel
    pad = ((kt - 1, 0), (kh // 2, kh // 2), (kw // 2, kw // 2))
    want = (
        jax.lax.conv_general_dilated(
            x,
            variables["params"]["kernel"],
            (1, 1, 1),
            pad,
            dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
            precision="highest",
        )
        + variables["params"]["bias"]
    )
    got = conv.apply(variables, x)
    assert got.shape == want.shape
    assert rel_err(got, want) <= 1e-6


def _original_state_dict(model) -> dict:
    """The diffusers state dict renamed to the original Wan2.1_VAE.pth keys, checked against diffusers'
    own ``convert_wan_vae_to_diffusers`` (which must map it back exactly)."""
    from diffusers.loaders.single_file_utils import convert_wan_vae_to_diffusers

    cfg = vae_config("tiny")
    to_original = {row[0]: row[1] for row in table(cfg)}
    state = model.state_dict()
    assert set(to_original) == set(state)
    original = {to_original[k]: v.clone() for k, v in state.items()}
    back = convert_wan_vae_to_diffusers(dict(original))
    assert set(back) == set(state)
    assert all(torch.equal(back[k], state[k]) for k in state)
    return original


def test_original_format_parity(reference, tmp_path):
    model, _, video, latents, ref = reference
    pth = tmp_path / "Wan2.1_VAE.pth"
    torch.save(_original_state_dict(model), pth)
    module, variables = load_torch("wan_vae", str(pth), **FP32)  # no config.json: inferred from shapes
    assert module.cfg == vae_config("tiny", **FP32)
    _check(module, variables, video, latents, ref)


@pytest.mark.slow
def test_bf16_default_and_strict_loading(reference, tmp_path):
    from safetensors.torch import save_file

    model, path, _, _, _ = reference
    module, variables = load_torch("wan_vae", path)  # frozen default: bf16 weights and compute
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree_util.tree_leaves(variables))
    images = np.tanh(np.random.default_rng(5).standard_normal((2, 1, HEIGHT, WIDTH, 3))).astype(np.float32)
    mean = _apply(module, variables, images, "encode")  # a batch of two single frames (images)
    assert mean.dtype == jnp.float32 and mean.shape == (2, 1, HEIGHT // 8, WIDTH // 8, 16)
    assert rel_err(mean, _torch_encode(model, images)) < 0.05

    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    del state["decoder.up_blocks.1.resnets.0.conv_shortcut.weight"]
    save_file(state, tmp_path / "cut.safetensors")
    with pytest.raises(KeyMapError, match=r"conv_shortcut"):
        load_torch("wan_vae", str(tmp_path / "cut.safetensors"))
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    state["encoder.extra.weight"] = torch.zeros(2)
    save_file(state, tmp_path / "extra.safetensors")
    with pytest.raises(KeyMapError, match=r"encoder\.extra\.weight"):
        load_torch("wan_vae", str(tmp_path / "extra.safetensors"))
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    state["encoder.mid_block.attentions.0.proj.weight"] = torch.zeros(64, 64, 1, 2)
    save_file(state, tmp_path / "shape.safetensors")
    with pytest.raises(KeyMapError, match=r"attentions_0/proj/kernel: shape"):
        load_torch("wan_vae", str(tmp_path / "shape.safetensors"))


def test_full_size_parameter_count():
    assert count_params(vae_config("wan2.1")) == 126_892_531


def test_frame_count_rules():
    cfg = vae_config("tiny", **FP32)
    module = WanVAE(cfg)
    variables = abstract_params(cfg)  # shapes only: the module's own checks run while tracing
    variables = {"params": variables}

    def shape(x, method):
        return jax.eval_shape(lambda v, y: module.apply(v, y, method=method), variables, x).shape

    for frames, latent_frames in ((1, 1), (5, 2), (17, 5)):
        mean_shape = shape(jax.ShapeDtypeStruct((2, frames, 16, 24, 3), jnp.float32), "encode")
        assert mean_shape == (2, latent_frames, 2, 3, 16)
        assert shape(jax.ShapeDtypeStruct(mean_shape, jnp.float32), "decode") == (2, frames, 16, 24, 3)
    for frames in (2, 4, 16, 18):
        with pytest.raises(ConfigError, match=rf"T={frames} frames; accepted frame counts are 1 \+ 4k \(1, 5, 9"):
            shape(jax.ShapeDtypeStruct((1, frames, 16, 24, 3), jnp.float32), "encode")
    assert cfg.latent_shape((2, 93, 704, 1280, 3)) == (2, 24, 88, 160, 16)
    assert cfg.video_shape((2, 24, 88, 160, 16)) == (2, 93, 704, 1280, 3)
    with pytest.raises(ConfigError, match="multiples of 8"):
        cfg.latent_shape((1, 17, 36, 56, 3))
    with pytest.raises(ConfigError, match=r"\[B, T, H, W, 3\]"):
        cfg.latent_shape((1, 17, 40, 56, 4))
    with pytest.raises(ConfigError, match="z_dim"):
        cfg.video_shape((1, 5, 5, 7, 8))


def test_normalize_roundtrip():
    g = np.random.default_rng(3)
    mean = jnp.asarray(g.standard_normal((2, 3, 4, 5, 16)), jnp.float32)
    z = normalize(mean)
    np.testing.assert_allclose(
        np.asarray(z), (np.asarray(mean) - np.array(LATENTS_MEAN)) / np.array(LATENTS_STD), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(np.asarray(denormalize(z)), np.asarray(mean), rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="16 channels"):
        normalize(jnp.zeros((1, 2, 3, 8)))


def test_published_statistics_match_diffusers_defaults():
    import inspect

    params = inspect.signature(diffusers.AutoencoderKLWan.__init__).parameters
    assert tuple(params["latents_mean"].default) == LATENTS_MEAN
    assert tuple(params["latents_std"].default) == LATENTS_STD


def test_config_validation_names_fields():
    with pytest.raises(ConfigError, match="temporal_downsample"):
        vae_config("tiny", temporal_downsample=(True, True))
    with pytest.raises(ConfigError, match="base_dim"):
        vae_config("tiny", base_dim=0)
    with pytest.raises(ConfigError, match="param_dtype"):
        vae_config("tiny", param_dtype="float16")
    with pytest.raises(ConfigError, match="no field"):
        vae_config("tiny", temperal_downsample=(False, True, True))
    with pytest.raises(ConfigError, match="preset"):
        vae_config("wan2.2")
    from agra_jax.models.vae import VAEConfig

    with pytest.raises(ConfigError, match="is_residual"):
        VAEConfig.from_diffusers({**TINY, "is_residual": True})
    assert WanVAE(vae_config("wan2.1")).cfg.param_dtype == "bfloat16"
