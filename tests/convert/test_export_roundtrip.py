"""torch -> JAX -> torch through the CLI (``to-jax`` then ``to-torch --src``) for every weights kind:
the exported directory loads strictly with diffusers / transformers ``from_pretrained`` and every tensor is
bit-identical to the original model's; bf16 exports load; bad kinds and mismatched configs fail clearly."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from agra_jax.convert.__main__ import main
from agra_jax.convert.io import read_state_dict
from tests.torch_helpers import randomize_, torchvision_resize_shim

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
transformers = pytest.importorskip("transformers")

COSMOS = dict(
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
)
DINO = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, image_size=70, patch_size=14)


def _cosmos():
    from diffusers.models.transformers import transformer_cosmos

    transformer_cosmos.transforms = torchvision_resize_shim()
    return diffusers.CosmosTransformer3DModel(**COSMOS), diffusers.CosmosTransformer3DModel


def _wan_vae():
    model = diffusers.AutoencoderKLWan(base_dim=8, dim_mult=[1, 2, 2, 2], temperal_downsample=[False, True, True])
    return model, diffusers.AutoencoderKLWan


def _dinov2():
    return transformers.Dinov2Model(transformers.Dinov2Config(**DINO)), transformers.Dinov2Model


def _dinov2_reg_swiglu():
    cfg = transformers.Dinov2WithRegistersConfig(**DINO, num_register_tokens=4, use_swiglu_ffn=True)
    return transformers.Dinov2WithRegistersModel(cfg), transformers.Dinov2WithRegistersModel


def _siglip():
    cfg = transformers.SiglipVisionConfig(
        hidden_size=48, intermediate_size=72, num_hidden_layers=2, num_attention_heads=3, image_size=80, patch_size=16
    )
    return transformers.SiglipVisionModel(cfg), transformers.SiglipVisionModel


CASES = {
    "cosmos": ("cosmos", _cosmos),
    "wan_vae": ("wan_vae", _wan_vae),
    "dinov2": ("dinov2", _dinov2),
    "dinov2_reg_swiglu": ("dinov2", _dinov2_reg_swiglu),
    "siglip": ("siglip", _siglip),
}


def _load_strict(cls, path, **kwargs):
    model, info = cls.from_pretrained(path, output_loading_info=True, **kwargs)
    for key in ("missing_keys", "unexpected_keys", "mismatched_keys", "error_msgs"):
        assert not info.get(key), (key, info[key])
    return model


@pytest.mark.parametrize("case", sorted(CASES))
def test_round_trip_is_bit_identical(case, tmp_path):
    kind, build = CASES[case]
    model, cls = build()
    randomize_(model.eval(), seed=len(case))
    src, conv, out = (str(tmp_path / d) for d in ("src", "jax", "torch"))
    model.save_pretrained(src)

    assert main(["to-jax", f"--kind={kind}", f"--src={src}", f"--out={conv}"]) == 0
    with open(os.path.join(conv, "meta.json")) as fh:
        assert json.load(fh)["kind"] == kind
    assert main(["to-torch", f"--src={conv}", f"--out={out}"]) == 0

    # the files: same keys, dtypes and bytes as what save_pretrained wrote
    original, exported = read_state_dict(src), read_state_dict(out)
    assert sorted(exported) == sorted(original)
    for key, value in original.items():
        assert exported[key].dtype == value.dtype, key
        np.testing.assert_array_equal(exported[key], value, err_msg=key)
    # and the library loads them strictly into an identical model
    back = _load_strict(cls, out)
    reference = model.state_dict()
    assert sorted(back.state_dict()) == sorted(reference)
    for key, value in back.state_dict().items():
        assert torch.equal(value, reference[key]), key


def test_bf16_export_loads(tmp_path):
    model, cls = _siglip()
    randomize_(model.eval(), seed=3)
    model.save_pretrained(tmp_path / "src")
    main(["to-jax", "--kind=siglip", f"--src={tmp_path / 'src'}", f"--out={tmp_path / 'jax'}"])
    main(["to-torch", f"--src={tmp_path / 'jax'}", f"--out={tmp_path / 'bf16'}", "--dtype=bfloat16"])
    back = _load_strict(cls, str(tmp_path / "bf16"), dtype=torch.bfloat16)
    for key, value in back.state_dict().items():
        assert value.dtype == torch.bfloat16, key
        assert torch.equal(value, model.state_dict()[key].to(torch.bfloat16)), key


def test_to_jax_output_is_accepted_by_init_fields(tmp_path):
    """The training config's ``init.*`` reader takes the directory and checks the architecture."""
    from agra_jax.config.errors import ConfigError
    from agra_jax.models.vae import abstract_params, vae_config
    from agra_jax.training.weights import load_checked, load_weights

    model, _ = _wan_vae()
    model.save_pretrained(tmp_path / "src")
    main(["to-jax", "--kind=wan_vae", f"--src={tmp_path / 'src'}", f"--out={tmp_path / 'jax'}"])
    conv = str(tmp_path / "jax")
    fits = vae_config("tiny").replace(base_dim=8, dim_mult=(1, 2, 2, 2))
    load_checked("wan_vae", conv, "init.vae", fits, abstract_params(fits))
    with pytest.raises(ConfigError, match=r"init.vae=.*jax does not match .*first mismatching tensor .*base_dim"):
        load_checked("wan_vae", conv, "init.vae", vae_config("tiny"), abstract_params(vae_config("tiny")))
    with pytest.raises(ConfigError, match="holds 'wan_vae' weights, expected 'cosmos'"):
        load_weights("cosmos", conv, "init.video_dit")


def test_unknown_kind_and_mismatched_config(tmp_path, capsys):
    from agra_jax.convert.export import export_weights
    from agra_jax.convert.jax_params import load_converted
    from agra_jax.convert.keymaps import KeyMapError

    with pytest.raises(SystemExit):
        main(["to-jax", "--kind=clip", f"--src={tmp_path}", f"--out={tmp_path / 'x'}"])
    assert "--kind='clip' unknown" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown weights kind"):
        export_weights("clip", {}, {}, str(tmp_path / "x"))

    model, _ = _dinov2()
    model.save_pretrained(tmp_path / "src")
    main(["to-jax", "--kind=dinov2", f"--src={tmp_path / 'src'}", f"--out={tmp_path / 'jax'}"])
    kind, cfg, params = load_converted(str(tmp_path / "jax"))
    with pytest.raises(KeyMapError, match=r"num_layers|blocks"):
        export_weights(kind, params, dict(cfg, num_layers=3), str(tmp_path / "bad"))
    with pytest.raises(KeyMapError, match=r"shape"):
        export_weights(kind, params, dict(cfg, mlp_dim=64), str(tmp_path / "bad"))
