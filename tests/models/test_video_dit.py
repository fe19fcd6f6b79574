"""Video DiT: parity with diffusers CosmosTransformer3DModel, NVIDIA-format import, taps, sharding,
full-size parameter count and input validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.convert import load_torch
from agra_jax.convert.cosmos import _TABLE, abstract_params
from agra_jax.convert.keymaps import KeyMapError
from agra_jax.models.video_dit import VideoDiT, init_video_dit
from agra_jax.models.video_dit_config import VideoDiTConfig, video_dit_config
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy, torchvision_resize_shim

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")

# Two tiny configs with non-square, non-power-of-two grids; the second has no text projection
# and a different RoPE split (head_dim 36 -> 12/12/12).
CONFIGS = {
    "proj": dict(
        diffusers=dict(
            in_channels=17,
            out_channels=16,
            num_attention_heads=2,
            attention_head_dim=24,
            num_layers=3,
            text_embed_dim=32,
            adaln_lora_dim=16,
            max_size=(16, 64, 64),
            patch_size=(1, 2, 2),
            rope_scale=(1.0, 3.0, 3.0),
            concat_padding_mask=True,
            extra_pos_embed_type=None,
            use_crossattn_projection=True,
            crossattn_proj_in_channels=48,
            encoder_hidden_states_channels=32,
        ),
        latent=(2, 3, 6, 10),
        text=(2, 7, 48),
    ),
    "noproj": dict(
        diffusers=dict(
            in_channels=17,
            out_channels=16,
            num_attention_heads=3,
            attention_head_dim=36,
            num_layers=2,
            text_embed_dim=40,
            adaln_lora_dim=12,
            max_size=(16, 64, 64),
            patch_size=(1, 2, 2),
            rope_scale=(1.0, 3.0, 3.0),
            concat_padding_mask=True,
            extra_pos_embed_type=None,
            use_crossattn_projection=False,
        ),
        latent=(1, 5, 10, 14),
        text=(1, 9, 40),
    ),
}


@pytest.fixture(scope="module", params=sorted(CONFIGS))
def reference(request, tmp_path_factory):
    from diffusers.models.transformers import transformer_cosmos

    transformer_cosmos.transforms = torchvision_resize_shim()
    spec = CONFIGS[request.param]
    model = diffusers.CosmosTransformer3DModel(**spec["diffusers"]).eval()
    randomize_(model, seed=1)
    path = tmp_path_factory.mktemp(request.param)
    model.save_pretrained(path)
    return request.param, spec, model, str(path)


def _inputs(spec, seed=0, conditioned=False, per_frame_sigma=False):
    g = np.random.default_rng(seed)
    b, t, h, w = spec["latent"]
    latents = g.standard_normal((b, t, h, w, 16)).astype(np.float32)
    sigma = g.uniform(0.05, 1.0, (b, t) if per_frame_sigma else (b,)).astype(np.float32)
    text = g.standard_normal(spec["text"]).astype(np.float32)
    cond = np.zeros((b, t), np.float32)
    if conditioned:
        cond[:, :1] = 1.0
    pad = (g.uniform(size=(1, h * 8 + 3, w * 8 - 5)) > 0.7).astype(np.float32)
    return latents, sigma, text, cond, pad


def _torch_forward(model, latents, sigma, text, cond, pad, taps=()):
    captured = {}
    hooks = [
        model.transformer_blocks[i].register_forward_hook(
            lambda _m, _i, out, i=i: captured.__setitem__(i, to_numpy(out))
        )
        for i in taps
    ]
    b, t = cond.shape
    timestep = torch.from_numpy(sigma)
    if sigma.ndim == 2:
        timestep = timestep.reshape(b, 1, t, 1, 1)
    with torch.no_grad():
        out = model(
            torch.from_numpy(latents).permute(0, 4, 1, 2, 3),
            timestep,
            torch.from_numpy(text),
            condition_mask=torch.from_numpy(cond)[:, None, :, None, None].expand(-1, 1, -1, *latents.shape[2:4]),
            padding_mask=torch.from_numpy(pad)[:, None],
            return_dict=False,
        )[0]
    for hook in hooks:
        hook.remove()
    return to_numpy(out.permute(0, 2, 3, 4, 1)), captured


@pytest.mark.parametrize("conditioned,per_frame", [(False, False), (True, True)])
def test_parity_with_diffusers(reference, conditioned, per_frame):
    _, spec, model, path = reference
    module, variables = load_torch("cosmos", path, qk_norm_eps=1e-5)  # diffusers' eps
    latents, sigma, text, cond, pad = _inputs(spec, conditioned=conditioned, per_frame_sigma=per_frame)
    n_layers = spec["diffusers"]["num_layers"]
    taps = (0, n_layers - 1)
    ref, ref_hidden = _torch_forward(model, latents, sigma, text, cond, pad, taps)
    ours, hidden = jax.jit(
        lambda v: module.apply(v, latents, sigma, text, condition_mask=cond, padding_mask=pad, taps=taps)
    )(variables)
    assert rel_err(ours, ref) <= 1e-5
    b, t, h, w = spec["latent"]
    for layer in taps:
        assert rel_err(hidden[layer], ref_hidden[layer].reshape(b, t, h // 2, w // 2, -1)) <= 1e-5


def test_eps_mismatch_is_visible(reference):
    """The qk-norm eps is a real difference: with NVIDIA's 1e-6 the diffusers (1e-5) output differs."""
    _, spec, model, path = reference
    module, variables = load_torch("cosmos", path)  # default: NVIDIA's 1e-6
    assert module.cfg.qk_norm_eps == 1e-6
    latents, sigma, text, cond, pad = _inputs(spec)
    ref, _ = _torch_forward(model, latents, sigma, text, cond, pad)
    ours = module.apply(variables, latents, sigma, text, condition_mask=cond, padding_mask=pad)
    assert rel_err(ours, ref) > 1e-7


def _nvidia_state_dict(model) -> dict:
    to_nvidia = {}
    for diff, nv, _, _ in _TABLE:
        if "{layer}" in diff:
            for i in range(len(model.transformer_blocks)):
                to_nvidia[diff.format(layer=i)] = nv.format(layer=i)
        else:
            to_nvidia[diff] = nv
    state = {"net." + to_nvidia[k]: v.clone() for k, v in model.state_dict().items()}
    # buffers the original carries that are not parameters
    state["net.pos_embedder.seq"] = torch.arange(8.0)
    state["net.accum_iteration"] = torch.tensor(3)
    state["net.blocks.0.self_attn.q_norm._extra_state"] = torch.zeros(0, dtype=torch.uint8)
    return state


def test_nvidia_format_parity(reference, tmp_path):
    _, spec, model, _ = reference
    pt = tmp_path / "model_ema_bf16.pt"
    torch.save(_nvidia_state_dict(model), pt)
    module, variables = load_torch("cosmos", str(pt), qk_norm_eps=1e-5)
    latents, sigma, text, cond, pad = _inputs(spec, seed=3, conditioned=True)
    ref, _ = _torch_forward(model, latents, sigma, text, cond, pad)
    ours = module.apply(variables, latents, sigma, text, condition_mask=cond, padding_mask=pad)
    assert rel_err(ours, ref) <= 1e-5


def test_single_safetensors_and_truncated_state_dict(reference, tmp_path):
    from safetensors.torch import save_file

    _, _, model, _ = reference
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(state, tmp_path / "full.safetensors")
    module, _ = load_torch("cosmos", str(tmp_path / "full.safetensors"))
    assert module.cfg.num_layers == len(model.transformer_blocks)
    del state["transformer_blocks.1.attn2.to_v.weight"]
    save_file(state, tmp_path / "cut.safetensors")
    with pytest.raises(KeyMapError, match=r"to_v"):
        load_torch("cosmos", str(tmp_path / "cut.safetensors"))
    state["unexpected.weight"] = torch.zeros(2)
    state["transformer_blocks.1.attn2.to_v.weight"] = torch.zeros(5, 5)
    save_file(state, tmp_path / "bad.safetensors")
    with pytest.raises(KeyMapError, match=r"unexpected\.weight|shape"):
        load_torch("cosmos", str(tmp_path / "bad.safetensors"))


def test_full_size_parameter_count():
    shapes = abstract_params(video_dit_config("cosmos_2b"))
    count = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(shapes))
    assert count == 2_059_174_912
    assert shapes["blocks"]["block"]["attn1"]["to_q"]["kernel"].shape == (28, 2048, 2048)


@pytest.mark.slow
def test_sharded_forward_equals_unsharded():
    from jax.sharding import NamedSharding, PartitionSpec

    from agra_jax.training.mesh import logical_shardings, make_mesh, unbox

    cfg = video_dit_config("tiny", num_heads=4, head_dim=12)
    model, boxed = init_video_dit(cfg, jax.random.PRNGKey(0))
    variables = unbox(boxed)
    g = np.random.default_rng(0)
    latents = jnp.asarray(g.standard_normal((4, 3, 6, 10, 16)), jnp.float32)
    sigma = jnp.asarray(g.uniform(size=(4,)), jnp.float32)
    text = jnp.asarray(g.standard_normal((4, 5, cfg.text_in_dim)), jnp.float32)
    expected = model.apply(variables, latents, sigma, text, taps=(1,))
    mesh = make_mesh((2, 2, 2, 1))
    param_sh = logical_shardings(jax.eval_shape(lambda: boxed), mesh)
    data_sh = NamedSharding(mesh, PartitionSpec(("data", "fsdp")))
    import flax.linen as nn

    from agra_jax.training.mesh import DEFAULT_RULES

    def fwd(v, x, s, c):
        with nn.logical_axis_rules(DEFAULT_RULES):
            return model.apply(v, x, s, c, taps=(1,))

    with jax.set_mesh(mesh):
        placed = jax.device_put(variables, unbox(param_sh))
        assert len(placed["params"]["blocks"]["block"]["ff"]["proj_in"]["kernel"].sharding.device_set) == 8
        got = jax.jit(fwd)(
            placed, jax.device_put(latents, data_sh), jax.device_put(sigma, data_sh), jax.device_put(text, data_sh)
        )
    np.testing.assert_allclose(np.asarray(got[0]), np.asarray(expected[0]), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(got[1][1]), np.asarray(expected[1][1]), rtol=1e-5, atol=1e-5)


def test_bad_inputs_fail_clearly():
    cfg = video_dit_config("tiny")
    model, variables = init_video_dit(cfg, jax.random.PRNGKey(0))
    text = jnp.zeros((1, 4, cfg.text_in_dim))
    with pytest.raises(ConfigError, match="latent_channels"):
        model.apply(variables, jnp.zeros((1, 2, 4, 4, 17)), jnp.zeros((1,)), text)
    big = VideoDiTConfig()
    with pytest.raises(ConfigError, match=r"max_size\[1\]"):
        big.validate_input((1, 2, 250, 8, 16))
    with pytest.raises(ConfigError, match="patch_size"):
        cfg.validate_input((1, 2, 5, 8, 16))
    with pytest.raises(ConfigError, match="num_layers"):
        model.apply(variables, jnp.zeros((1, 2, 4, 4, 16)), jnp.zeros((1,)), text, taps=(9,))
    with pytest.raises(ConfigError, match="dtype"):
        video_dit_config("tiny", dtype="float16")
    with pytest.raises(ConfigError, match="no field"):
        video_dit_config("tiny", num_blocks=3)


@pytest.mark.slow
def test_bf16_compute_keeps_fp32_islands():
    cfg = video_dit_config("tiny", dtype="bfloat16", remat="save_attn")
    model, variables = init_video_dit(cfg, jax.random.PRNGKey(0))
    g = np.random.default_rng(1)
    args = (
        jnp.asarray(g.standard_normal((1, 2, 4, 6, 16)), jnp.float32),
        jnp.array([0.4]),
        jnp.asarray(g.standard_normal((1, 3, cfg.text_in_dim)), jnp.float32),
    )
    out_bf16 = model.apply(variables, *args)
    out_f32 = VideoDiT(cfg.replace(dtype="float32", remat="none")).apply(variables, *args)
    assert out_bf16.dtype == jnp.float32  # final layer is an fp32 island
    assert rel_err(out_bf16, out_f32) < 5e-2
    grads = jax.grad(lambda v: jnp.sum(model.apply(v, *args) ** 2))(variables)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(grads))


@pytest.mark.parametrize("video_format", ["diffusers", "nvidia"])
def test_export_round_trip_is_bit_identical(reference, tmp_path, video_format):
    from agra_jax.convert.export import export_video_dit

    _, spec, model, path = reference
    module, variables = load_torch("cosmos", path, qk_norm_eps=1e-5)
    export_video_dit(variables["params"], module.cfg, str(tmp_path), video_format=video_format)
    if video_format == "diffusers":
        back = diffusers.CosmosTransformer3DModel.from_pretrained(str(tmp_path))  # strict: no missing keys
        for key, value in model.state_dict().items():
            assert torch.equal(back.state_dict()[key], value), key
    module2, variables2 = load_torch("cosmos", str(tmp_path), qk_norm_eps=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(variables2), jax.tree_util.tree_leaves(variables), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_bf16_export_loads(reference, tmp_path):
    from agra_jax.convert.export import export_video_dit

    _, spec, model, path = reference
    module, variables = load_torch("cosmos", path)
    export_video_dit(variables["params"], module.cfg, str(tmp_path), dtype="bfloat16")
    back = diffusers.CosmosTransformer3DModel.from_pretrained(str(tmp_path), torch_dtype=torch.bfloat16)
    assert next(back.parameters()).dtype == torch.bfloat16
