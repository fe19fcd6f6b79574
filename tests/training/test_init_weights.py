"""Bad pretrained weights fail clearly (issue 24, bad input): an ``init.*`` directory of the wrong kind names the
path and what its config.json says it holds; one of the wrong width names the path and the first mismatching
tensor; a transformers DINOv2 at the run's width loads at another input size than it was saved for
(target.image_size only resizes its position grid)."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
diffusers = pytest.importorskip("diffusers")
transformers = pytest.importorskip("transformers")

from agra_jax.config.errors import ConfigError  # noqa: E402
from agra_jax.convert import cosmos  # noqa: E402
from agra_jax.demo import MICRO_COSMOS  # noqa: E402
from agra_jax.models import vae as vae_lib  # noqa: E402
from agra_jax.models.wam_config import wam_config  # noqa: E402
from agra_jax.training.frozen import target_params, vae_params  # noqa: E402
from agra_jax.training.targets import TargetSpec  # noqa: E402
from agra_jax.training.weights import load_checked  # noqa: E402
from tests.helpers import config_file, vae_init_config  # noqa: E402

MICRO = vae_lib.vae_config("micro", param_dtype="float32", dtype="float32")


def _dinov2(path, hidden: int, image_size: int = 64) -> str:
    cfg = transformers.Dinov2Config(hidden_size=hidden, num_hidden_layers=2, num_attention_heads=2, mlp_ratio=2,
                                    patch_size=8, image_size=image_size)  # fmt: skip
    transformers.Dinov2Model(cfg).save_pretrained(path)
    return str(path)


def test_vae_of_another_width_names_the_first_tensor(tmp_path):
    wide = diffusers.AutoencoderKLWan(base_dim=8, dim_mult=[1, 2, 4, 4], num_res_blocks=2, attn_scales=[],
                                      temperal_downsample=[False, True, True])  # fmt: skip
    wide.save_pretrained(tmp_path / "vae")
    want = (
        rf"init.vae={tmp_path / 'vae'} does not match the configured architecture: first mismatching tensor "
        r"\['decoder'\].* has shape \(.*\) in the file, \(.*\) in the configured"
    )
    with pytest.raises(ConfigError, match=want):
        vae_params(vae_init_config(str(tmp_path / "vae")), MICRO)


def test_weights_of_another_kind_name_what_they_hold(tmp_path):
    dino = _dinov2(tmp_path / "dino", 20)
    with pytest.raises(ConfigError, match=rf"init.vae={dino} is not a Wan2.1 VAE checkpoint \(config.json says "
                       r"architectures=\['Dinov2Model'\]\)"):  # fmt: skip
        vae_params(vae_init_config(dino), MICRO)
    video = wam_config("tiny").video
    with pytest.raises(ConfigError, match=rf"init.video_dit={dino} is not a Cosmos-Predict2.5 video DiT checkpoint"):
        load_checked("cosmos", dino, "init.video_dit", video, cosmos.abstract_params(video))


def test_video_dit_of_another_width(tmp_path):
    video = wam_config("tiny").video  # the shipped micro Cosmos has the toy preset's widths
    with pytest.raises(ConfigError, match=rf"init.video_dit={MICRO_COSMOS} does not match .*first mismatching tensor"):
        load_checked("cosmos", MICRO_COSMOS, "init.video_dit", video, cosmos.abstract_params(video))


def test_target_encoder_width_and_input_size(tmp_path):
    config = config_file("demo", "target=dinov2", "--config.target.source=hf", "--config.target.image_size=96")
    spec = TargetSpec.from_config(config.target, wam_config(config.model.preset))
    with config.unlocked():
        config.init.target = _dinov2(tmp_path / "ok", spec.dim)  # saved for 64 px (an 8x8 grid), run at 96 px
    target_params(config, spec)
    with config.unlocked():
        config.init.target = _dinov2(tmp_path / "wide", spec.dim + 4)
    with pytest.raises(ConfigError, match=rf"init.target={tmp_path / 'wide'} does not match .*first mismatching "
                       r"tensor .*has shape"):  # fmt: skip
        target_params(config, spec)
