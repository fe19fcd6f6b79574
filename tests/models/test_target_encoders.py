"""Target encoders: torch resize kernels, parity with transformers Dinov2Model / Dinov2WithRegistersModel /
SiglipVisionModel through save_pretrained -> load_torch, official .pth semantics (fused qkv, +0.1 offset),
key formats, full-size parameter counts and input validation."""

from __future__ import annotations

import dataclasses
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.config.errors import ConfigError
from agra_jax.convert import load_torch
from agra_jax.convert.keymaps import KeyMapError
from agra_jax.models.target_encoder_config import dinov2_config, siglip_config
from agra_jax.models.target_encoders import param_count, preprocess
from agra_jax.models.vit_resize import resize_2d, resize_matrix, resize_pos_grid
from tests.helpers import rel_err
from tests.torch_helpers import randomize_, to_numpy

torch = pytest.importorskip("torch")
transformers = pytest.importorskip("transformers")
F = torch.nn.functional

# Tiny configs on the real patch-14, 518 px (37x37) position grid; inputs 224x336 (16x24, non-square) and 448.
DINO = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=518, patch_size=14)
INPUTS = [(2, 224, 336), (1, 448, 448)]


_JITTED: dict = {}


def _apply(encoder, variables, x, mask=None, return_all=False):
    """``encoder.apply`` under one cached ``jax.jit`` per (module, return_all): one compile per input shape."""
    key = (encoder, return_all)
    if key not in _JITTED:
        _JITTED[key] = jax.jit(lambda v, x, m: encoder.apply(v, x, m, return_all=return_all))
    return _JITTED[key](variables, jnp.asarray(x), None if mask is None else jnp.asarray(mask))


def _pixels(shape, seed=0):
    b, h, w = shape
    return np.random.default_rng(seed).standard_normal((b, h, w, 3)).astype(np.float32)


def _torch_interp(x: np.ndarray, mode: str, antialias: bool, **kw) -> np.ndarray:
    """``[H, W, C]`` numpy through ``F.interpolate`` (NCHW), back to ``[h, w, C]``."""
    t = torch.from_numpy(x).permute(2, 0, 1)[None]
    return to_numpy(F.interpolate(t, mode=mode, antialias=antialias, align_corners=False, **kw)[0].permute(1, 2, 0))


# ---------------------------------------------------------------- resize kernels


@pytest.mark.parametrize("mode", ["bicubic", "bilinear"])
@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("out_hw", [(32, 32), (16, 24), (12, 21), (45, 50)])
def test_resize_matrix_matches_torch(mode, antialias, out_hw):
    x = np.random.default_rng(1).standard_normal((37, 37, 5)).astype(np.float32)
    ref = _torch_interp(x, mode, antialias, size=out_hw)
    ours = resize_2d(jnp.asarray(x), out_hw, method="cubic" if mode == "bicubic" else "linear", antialias=antialias)
    assert rel_err(ours, ref) <= 1e-6


@pytest.mark.parametrize("out_hw", [(32, 32), (16, 24), (16, 16)])
def test_offset_rule_matches_official_scale_factor(out_hw):
    """Official plain DINOv2: F.interpolate(bicubic, scale_factor=((h + 0.1) / M, (w + 0.1) / M))."""
    m = 37
    grid = np.random.default_rng(2).standard_normal((m, m, 6)).astype(np.float32)
    sf = (float(out_hw[0] + 0.1) / m, float(out_hw[1] + 0.1) / m)
    ref = _torch_interp(grid, "bicubic", False, scale_factor=sf)
    ours = resize_pos_grid(jnp.asarray(grid), out_hw, "offset")
    assert rel_err(ours, ref) <= 1e-6
    # and the rules genuinely differ from each other (so choosing the source's rule matters)
    assert rel_err(resize_pos_grid(jnp.asarray(grid), out_hw, "size"), ref) > 1e-3
    assert rel_err(resize_pos_grid(jnp.asarray(grid), out_hw, "antialias"), ref) > 1e-3


def test_jax_cubic_is_not_torch_bicubic():
    """Why the separable matrices exist: jax.image.resize's cubic (A=-0.5) differs from torch's (A=-0.75)."""
    x = np.random.default_rng(3).standard_normal((37, 37, 4)).astype(np.float32)
    ref = _torch_interp(x, "bicubic", False, size=(32, 32))
    assert rel_err(jax.image.resize(jnp.asarray(x), (32, 32, 4), "cubic", antialias=False), ref) > 1e-3
    assert np.allclose(resize_matrix(37, 32, "cubic").sum(1), 1.0, atol=1e-6)


# ---------------------------------------------------------------- HF parity through save_pretrained


def _hf_dinov2(registers: bool, swiglu: bool, seed: int):
    if registers:
        cfg = transformers.Dinov2WithRegistersConfig(**DINO, num_register_tokens=4, use_swiglu_ffn=swiglu)
        model = transformers.Dinov2WithRegistersModel(cfg)
    else:
        cfg = transformers.Dinov2Config(**DINO, use_swiglu_ffn=swiglu)
        model = transformers.Dinov2Model(cfg)
    model = model.eval()
    randomize_(model, seed=seed, std=0.2)
    return model


@pytest.fixture(scope="module", params=[(False, False), (False, True), (True, False), (True, True)], ids=str)
def hf_dinov2(request, tmp_path_factory):
    registers, swiglu = request.param
    model = _hf_dinov2(registers, swiglu, seed=3 + 2 * registers + swiglu)
    path = tmp_path_factory.mktemp(f"dinov2_r{int(registers)}_s{int(swiglu)}")
    model.save_pretrained(path)
    encoder, variables = load_torch("dinov2", str(path), dtype="float32", param_dtype="float32")
    return model, encoder, variables, str(path)


def test_save_pretrained_writes_hub_names(hf_dinov2):
    """transformers 5 renames modules in memory but writes the hub (v4) names; we read those."""
    from safetensors.numpy import load_file

    model, _, _, path = hf_dinov2
    keys = set(load_file(f"{path}/model.safetensors"))
    assert "encoder.layer.0.attention.attention.query.weight" in keys
    assert "encoder.layer.0.layer_scale1.lambda1" in keys
    assert "encoder.layer.0.attention.q_proj.weight" in model.state_dict()  # the in-memory name differs
    if model.config.use_swiglu_ffn:
        assert "encoder.layer.0.mlp.weights_in.weight" in keys


@pytest.mark.parametrize("shape", INPUTS, ids=str)
def test_dinov2_matches_transformers(hf_dinov2, shape):
    """At the non-square input some patches are also masked (``bool_masked_pos`` / our ``mask``)."""
    model, encoder, variables, _ = hf_dinov2
    b, h, w = shape
    x = _pixels(shape, seed=shape[1])
    mask = np.random.default_rng(4).uniform(size=(b, h // 14, w // 14)) > 0.6 if h != w else None
    with torch.no_grad():
        kw = {} if mask is None else {"bool_masked_pos": torch.from_numpy(mask.reshape(b, -1))}
        out = model(torch.from_numpy(x).permute(0, 3, 1, 2), **kw)
    ref = to_numpy(out.last_hidden_state)
    ours = _apply(encoder, variables, x, mask, return_all=True)
    prefix = 1 + encoder.cfg.num_registers
    patches_ref = ref[:, prefix:].reshape(b, h // 14, w // 14, -1)
    assert ours["patch_tokens"].shape == patches_ref.shape
    assert rel_err(ours["patch_tokens"], patches_ref) <= 1e-5
    assert rel_err(ours["cls_token"], ref[:, 0]) <= 1e-5
    assert rel_err(ours["pooled"], to_numpy(out.pooler_output)) <= 1e-5
    if encoder.cfg.num_registers:
        assert rel_err(ours["register_tokens"], ref[:, 1:prefix]) <= 1e-5


def test_dinov2_config_read_from_the_files(hf_dinov2):
    model, encoder, _, _ = hf_dinov2
    cfg = encoder.cfg
    assert cfg.pos_resize == ("antialias" if cfg.num_registers else "size")  # HF rules
    swiglu = model.config.use_swiglu_ffn
    assert (cfg.pos_grid, cfg.num_heads, cfg.ffn) == (37, 2, "swiglu" if swiglu else "mlp")
    assert cfg.mlp_dim == (model.encoder.layer[0].mlp.up_proj.out_features if swiglu else 128)


def test_dinov2_v5_in_memory_names_load_the_same(hf_dinov2, tmp_path):
    """A raw ``state_dict()`` of a transformers-5 model (q_proj / gate_proj / up_proj) maps to the same tree."""
    from safetensors.torch import save_file

    model, encoder, variables, path = hf_dinov2
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(tmp_path / "model.safetensors"))
    (tmp_path / "config.json").write_text(open(f"{path}/config.json").read())
    _, v5 = load_torch("dinov2", str(tmp_path), dtype="float32", param_dtype="float32")
    jax.tree_util.tree_map(np.testing.assert_array_equal, v5, variables)


def test_frozen_weights_default_to_bf16(tmp_path):
    model = _hf_dinov2(registers=False, swiglu=True, seed=8)
    model.save_pretrained(tmp_path)
    encoder, variables = load_torch("dinov2", str(tmp_path))
    assert {x.dtype for x in jax.tree_util.tree_leaves(variables)} == {jnp.dtype("bfloat16")}
    x = _pixels((1, 112, 168))
    out = _apply(encoder, variables, x)
    assert out.dtype == jnp.bfloat16 and bool(jnp.all(jnp.isfinite(out.astype(jnp.float32))))
    with torch.no_grad():
        ref = to_numpy(model(torch.from_numpy(x).permute(0, 3, 1, 2)).last_hidden_state)[:, 1:].reshape(out.shape)
    assert rel_err(out, ref) <= 3e-2  # bf16 weights and compute stay close to the fp32 reference


@pytest.fixture(scope="module", params=[True, False], ids=["head", "nohead"])
def hf_siglip(request, tmp_path_factory):
    cfg = transformers.SiglipVisionConfig(
        hidden_size=48,
        intermediate_size=72,
        num_hidden_layers=2,
        num_attention_heads=3,
        image_size=224,
        patch_size=16,
        vision_use_head=request.param,
    )
    model = transformers.SiglipVisionModel(cfg).eval()
    randomize_(model, seed=11, std=0.2)
    path = tmp_path_factory.mktemp(f"siglip_{request.param}")
    model.save_pretrained(path)
    encoder, variables = load_torch("siglip", str(path), dtype="float32", param_dtype="float32")
    return model, encoder, variables


def test_siglip_matches_transformers(hf_siglip):
    model, encoder, variables = hf_siglip
    shapes = [(2, 160, 272), (1, 224, 224)] if encoder.cfg.use_head else [(2, 160, 272)]
    for shape in shapes:
        x = _pixels(shape, seed=shape[2])
        with torch.no_grad():
            out = model(torch.from_numpy(x).permute(0, 3, 1, 2), interpolate_pos_encoding=True)
        b, h, w = shape
        ref = to_numpy(out.last_hidden_state).reshape(b, h // 16, w // 16, -1)
        ours = _apply(encoder, variables, x, return_all=True)
        assert rel_err(ours["patch_tokens"], ref) <= 1e-5, shape
        if encoder.cfg.use_head:
            assert rel_err(ours["pooled"], to_numpy(out.pooler_output)) <= 1e-5, shape
        else:
            assert "pooled" not in ours


def test_siglip_full_model_checkpoint(tmp_path):
    """A ``SiglipModel`` checkpoint (``vision_model.`` prefix + text tower) loads the vision tower."""
    vision = dict(hidden_size=32, intermediate_size=40, num_hidden_layers=1, num_attention_heads=2, image_size=64)
    text = dict(hidden_size=32, intermediate_size=40, num_hidden_layers=1, num_attention_heads=2, vocab_size=50)
    model = transformers.SiglipModel(transformers.SiglipConfig(vision_config=vision, text_config=text)).eval()
    randomize_(model, seed=5)
    model.save_pretrained(tmp_path)
    encoder, variables = load_torch("siglip", str(tmp_path), dtype="float32", param_dtype="float32")
    x = _pixels((1, 64, 64))
    with torch.no_grad():
        ref = to_numpy(model.vision_model(torch.from_numpy(x).permute(0, 3, 1, 2)).last_hidden_state)
    assert rel_err(_apply(encoder, variables, x), ref.reshape(1, 4, 4, -1)) <= 1e-5


# ---------------------------------------------------------------- official .pth semantics


def _official_state_dict(model) -> dict:
    """HF weights re-laid out as DinoVisionTransformer.state_dict() (fused qkv, ls*.gamma, w12/w3)."""
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    out = {
        "cls_token": sd.pop("embeddings.cls_token"),
        "mask_token": sd.pop("embeddings.mask_token"),
        "pos_embed": sd.pop("embeddings.position_embeddings"),
        "patch_embed.proj.weight": sd.pop("embeddings.patch_embeddings.projection.weight"),
        "patch_embed.proj.bias": sd.pop("embeddings.patch_embeddings.projection.bias"),
        "norm.weight": sd.pop("layernorm.weight"),
        "norm.bias": sd.pop("layernorm.bias"),
    }
    if "embeddings.register_tokens" in sd:
        out["register_tokens"] = sd.pop("embeddings.register_tokens")
    for i in range(model.config.num_hidden_layers):
        p, o = f"encoder.layer.{i}.", f"blocks.{i}."
        for t in ("weight", "bias"):
            qkv = [sd.pop(f"{p}attention.{n}_proj.{t}") for n in "qkv"]
            out[f"{o}attn.qkv.{t}"] = torch.cat(qkv, 0)
            out[f"{o}attn.proj.{t}"] = sd.pop(f"{p}attention.o_proj.{t}")
            for n in ("norm1", "norm2"):
                out[f"{o}{n}.{t}"] = sd.pop(f"{p}{n}.{t}")
            if model.config.use_swiglu_ffn:
                out[f"{o}mlp.w12.{t}"] = torch.cat([sd.pop(f"{p}mlp.gate_proj.{t}"), sd.pop(f"{p}mlp.up_proj.{t}")])
                out[f"{o}mlp.w3.{t}"] = sd.pop(f"{p}mlp.down_proj.{t}")
            else:
                out[f"{o}mlp.fc1.{t}"] = sd.pop(f"{p}mlp.fc1.{t}")
                out[f"{o}mlp.fc2.{t}"] = sd.pop(f"{p}mlp.fc2.{t}")
        out[f"{o}ls1.gamma"] = sd.pop(f"{p}layer_scale1.lambda1")
        out[f"{o}ls2.gamma"] = sd.pop(f"{p}layer_scale2.lambda1")
    assert not sd, sorted(sd)
    return out


def _official_forward(sd: dict, x, heads: int, offset: float, antialias: bool) -> np.ndarray:
    """``DinoVisionTransformer.forward_features(x)["x_norm_patchtokens"]`` written from the official code
    (dinov2/models/vision_transformer.py, layers/{attention,block,swiglu_ffn}.py) with torch ops."""
    patch = sd["patch_embed.proj.weight"].shape[-1]
    b, _, w, h = x.shape  # the official code names dim 2 "w"
    t = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=patch).flatten(2).transpose(1, 2)
    t = torch.cat((sd["cls_token"].expand(b, -1, -1), t), dim=1)
    npatch, n = t.shape[1] - 1, sd["pos_embed"].shape[1] - 1
    pos = sd["pos_embed"]
    if not (npatch == n and w == h):
        pos = pos.float()
        dim, w0, h0, m = t.shape[-1], w // patch, h // patch, int(math.sqrt(n))
        kwargs = {"scale_factor": (float(w0 + offset) / m, float(h0 + offset) / m)} if offset else {"size": (w0, h0)}
        grid = pos[:, 1:].reshape(1, m, m, dim).permute(0, 3, 1, 2)
        grid = F.interpolate(grid, mode="bicubic", antialias=antialias, **kwargs)
        assert (w0, h0) == grid.shape[-2:]
        pos = torch.cat((pos[:, 0].unsqueeze(0), grid.permute(0, 2, 3, 1).reshape(1, -1, dim)), dim=1)
    t = t + pos
    regs = sd.get("register_tokens")
    if regs is not None:
        t = torch.cat((t[:, :1], regs.expand(b, -1, -1), t[:, 1:]), dim=1)
    i = 0
    while f"blocks.{i}.norm1.weight" in sd:
        p = lambda name, i=i: sd[f"blocks.{i}.{name}"]  # noqa: B023
        c = t.shape[-1]
        y = F.layer_norm(t, (c,), p("norm1.weight"), p("norm1.bias"), eps=1e-6)
        qkv = F.linear(y, p("attn.qkv.weight"), p("attn.qkv.bias")).reshape(b, -1, 3, heads, c // heads)
        q, k, v = qkv.permute(2, 0, 3, 1, 4)
        attn = ((q * (c // heads) ** -0.5) @ k.transpose(-2, -1)).softmax(dim=-1)
        y = (attn @ v).transpose(1, 2).reshape(b, -1, c)
        t = t + p("ls1.gamma") * F.linear(y, p("attn.proj.weight"), p("attn.proj.bias"))
        y = F.layer_norm(t, (c,), p("norm2.weight"), p("norm2.bias"), eps=1e-6)
        if f"blocks.{i}.mlp.w12.weight" in sd:
            x1, x2 = F.linear(y, p("mlp.w12.weight"), p("mlp.w12.bias")).chunk(2, dim=-1)
            y = F.linear(F.silu(x1) * x2, p("mlp.w3.weight"), p("mlp.w3.bias"))
        else:
            y = F.linear(
                F.gelu(F.linear(y, p("mlp.fc1.weight"), p("mlp.fc1.bias"))), p("mlp.fc2.weight"), p("mlp.fc2.bias")
            )
        t = t + p("ls2.gamma") * y
        i += 1
    t = F.layer_norm(t, (t.shape[-1],), sd["norm.weight"], sd["norm.bias"], eps=1e-6)
    return to_numpy(t[:, 1 + (0 if regs is None else regs.shape[1]) :])


@pytest.mark.parametrize(
    "registers,swiglu,shapes", [(False, False, INPUTS), (False, True, INPUTS[:1]), (True, True, INPUTS[:1])]
)
def test_official_pth_matches_official_semantics(registers, swiglu, shapes, tmp_path):
    model = _hf_dinov2(registers, swiglu, seed=21)
    sd = _official_state_dict(model)
    torch.save(sd, tmp_path / "dinov2_official.pth")
    # official files carry no head count (real models: D / 64, the default); this tiny one has 2 heads
    path = str(tmp_path / "dinov2_official.pth")
    encoder, variables = load_torch("dinov2", path, num_heads=2, dtype="float32", param_dtype="float32")
    assert encoder.cfg.pos_resize == ("antialias" if registers else "offset")
    for shape in shapes:
        x = _pixels(shape, seed=7)
        ref = _official_forward(sd, torch.from_numpy(x).permute(0, 3, 1, 2), 2, 0.0 if registers else 0.1, registers)
        ours = _apply(encoder, variables, x)
        assert rel_err(ours, ref.reshape(ours.shape)) <= 1e-5, shape
    if not (registers or swiglu):  # plain models: the HF rule (size=) gives different numbers than the official one
        hf_rule = type(encoder)(dataclasses.replace(encoder.cfg, pos_resize="size"))
        assert rel_err(_apply(hf_rule, variables, x), ref.reshape(ours.shape)) > 1e-4


def test_official_chunked_blocks_and_strictness(tmp_path):
    model = _hf_dinov2(False, False, seed=2)
    sd = _official_state_dict(model)
    chunked = {(k.replace("blocks.", "blocks.0.", 1) if k.startswith("blocks.") else k): v for k, v in sd.items()}
    torch.save(chunked, tmp_path / "chunked.pth")
    torch.save(sd, tmp_path / "flat.pth")
    _, a = load_torch("dinov2", str(tmp_path / "chunked.pth"), num_heads=2)
    _, b = load_torch("dinov2", str(tmp_path / "flat.pth"), num_heads=2)
    jax.tree_util.tree_map(np.testing.assert_array_equal, a, b)
    torch.save({**sd, "blocks.0.attn.extra.weight": torch.zeros(3)}, tmp_path / "extra.pth")
    with pytest.raises(KeyMapError, match="unexpected keys"):
        load_torch("dinov2", str(tmp_path / "extra.pth"), num_heads=2)
    torch.save({k: v for k, v in sd.items() if k != "blocks.0.ls2.gamma"}, tmp_path / "missing.pth")
    with pytest.raises(KeyMapError, match="stacked keys incomplete"):
        load_torch("dinov2", str(tmp_path / "missing.pth"), num_heads=2)


# ---------------------------------------------------------------- full-size configs and validation

# Exact parameter counts (eval_shape; include mask_token and the 37x37+1 position table; = transformers).
# Published (dinov2 README): 21 M / 86 M / 300 M / 1,100 M.
DINOV2_PARAMS = {
    ("s", False): 22_056_576,
    ("s", True): 22_058_112,
    ("b", False): 86_580_480,
    ("b", True): 86_583_552,
    ("l", False): 304_368_640,
    ("l", True): 304_372_736,
    ("g", False): 1_136_480_768,
    ("g", True): 1_136_486_912,
}


@pytest.mark.parametrize("size,registers", sorted(DINOV2_PARAMS))
def test_dinov2_param_counts(size, registers):
    cfg = dinov2_config(size, registers)
    ours = param_count(cfg)
    assert ours == DINOV2_PARAMS[(size, registers)]
    hidden = cfg.hidden_size
    kw = dict(
        hidden_size=hidden,
        num_hidden_layers=cfg.num_layers,
        num_attention_heads=cfg.num_heads,
        image_size=518,
        patch_size=14,
        use_swiglu_ffn=size == "g",
    )
    with torch.device("meta"):
        if registers:
            ref = transformers.Dinov2WithRegistersModel(transformers.Dinov2WithRegistersConfig(**kw))
        else:
            ref = transformers.Dinov2Model(transformers.Dinov2Config(**kw))
    assert ours == sum(p.numel() for p in ref.parameters())


def test_siglip_so400m_param_count():
    cfg = siglip_config("siglip-so400m-patch14-384")
    with torch.device("meta"):
        ref = transformers.SiglipVisionModel(
            transformers.SiglipVisionConfig(
                hidden_size=1152,
                intermediate_size=4304,
                num_hidden_layers=27,
                num_attention_heads=16,
                image_size=384,
                patch_size=14,
            )
        )
    assert param_count(cfg) == sum(p.numel() for p in ref.parameters()) == 428_225_600
    assert cfg.patch_grid(*cfg.image_size) == (27, 27)


def test_config_validation_names_fields():
    with pytest.raises(ConfigError, match="num_heads"):
        dinov2_config("s", num_heads=5)
    with pytest.raises(ConfigError, match="pos_resize"):
        dinov2_config("s", pos_resize="bilinear")
    with pytest.raises(ConfigError, match="image_size"):
        dinov2_config("s", image_size=(448, 450))
    with pytest.raises(ConfigError, match="num_registers"):
        siglip_config(num_registers=4)
    with pytest.raises(ValueError, match="multiples of patch_size=14"):
        dinov2_config("s").patch_grid(224, 230)


def test_preprocess_resizes_and_normalises():
    frames = np.random.default_rng(0).integers(0, 256, (2, 192, 336, 3), dtype=np.uint8)
    cfg = dinov2_config("s")
    x = preprocess(jnp.asarray(frames), cfg)
    assert x.shape == (2, 448, 448, 3) and x.dtype == jnp.float32
    t = torch.from_numpy(frames).permute(0, 3, 1, 2).float()
    ref = F.interpolate(t, size=(448, 448), mode="bicubic", antialias=True, align_corners=False).clamp(0, 255) / 255
    ref = (ref - torch.tensor(cfg.mean)[:, None, None]) / torch.tensor(cfg.std)[:, None, None]
    assert rel_err(x, to_numpy(ref.permute(0, 2, 3, 1))) <= 1e-6
    same = preprocess(jnp.full((1, 448, 448, 3), 255, jnp.uint8), siglip_config(image_size=(448, 448)))
    np.testing.assert_allclose(np.asarray(same), 1.0, rtol=0, atol=1e-6)  # SigLIP: (1 - 0.5) / 0.5


def test_loader_errors_are_clear(tmp_path):
    from safetensors.numpy import save_file

    save_file({"foo.weight": np.zeros((2, 2), np.float32)}, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match="not DINOv2"):
        load_torch("dinov2", str(tmp_path))
    with pytest.raises(ValueError, match="not a SigLIP"):
        load_torch("siglip", str(tmp_path))
    model = _hf_dinov2(False, False, seed=1)
    model.save_pretrained(tmp_path / "relu")
    cfg = json.loads((tmp_path / "relu" / "config.json").read_text())
    (tmp_path / "relu" / "config.json").write_text(json.dumps({**cfg, "hidden_act": "relu"}))
    with pytest.raises(ValueError, match="hidden_act"):
        load_torch("dinov2", str(tmp_path / "relu"))
    encoder, variables = load_torch("dinov2", _save(model, tmp_path / "ok"))
    with pytest.raises(ValueError, match="multiples of patch_size"):
        encoder.apply(variables, jnp.zeros((1, 224, 230, 3)))


def _save(model, path) -> str:
    model.save_pretrained(path)
    return str(path)
