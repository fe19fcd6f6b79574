"""The paper's sweeps as command-line fields (``model.agra_layers``, ``model.bridge_taps``, ``model.bridge_shared``),
parsed by the same ``config_flags`` the entry point uses, reaching the WAMConfig; impossible combinations fail
naming the field; the variant picks its own target encoder; ``configs/sim.py``'s short stage 1."""

from __future__ import annotations

import pytest
from absl import flags
from ml_collections import config_flags

from agra_jax.config.errors import ConfigError
from agra_jax.config.typed import wam_config_from
from agra_jax.training.targets import TargetSpec
from tests.helpers import REPO, config_file


def parse(config: str, *overrides: str):
    """``--config=configs/<config> --config.a.b=...`` through absl + ml_collections, as ``python -m agra_jax.train``."""
    argv = ["train", f"--config={REPO / 'configs' / config}", *overrides]
    fv = flags.FlagValues()
    holder = config_flags.DEFINE_config_file("config", None, flag_values=fv, lock_config=True, sys_argv=argv)
    fv(argv)
    return holder.value


def test_sweep_fields_from_the_command_line():
    config = parse(
        "real.py:variant=agra_l8",
        "--config.model.agra_layers=(4,)",
        "--config.model.bridge_taps=(1, 5)",
        "--config.model.bridge_shared=False",
    )
    cfg = wam_config_from(config)
    assert cfg.agra_layers == (4,) and cfg.bridge_sources == (1, 5) and not cfg.bridge.shared
    assert cfg.bridge_layers == (1, 1, 1, 1, 5, 5, 5, 5)  # block j reads tap j S / N
    assert cfg.bridge.per_tap(cfg.video.num_layers, cfg.action.num_blocks)
    assert cfg.pass_taps() == {"video": (), "action_cond": (1, 4, 5)}
    multi = wam_config_from(parse("real.py", "--config.model.agra_layers=(4, 8, 12)", "--config.model.bridge_taps=8"))
    assert multi.agra_layers == (4, 8, 12) and multi.bridge_layers == (8,) * 8 and multi.bridge.shared
    # unset fields keep the variant's presets (the fields are placeholders, None)
    assert wam_config_from(parse("real.py:variant=agra_l15")).agra_layers == (15,)
    assert wam_config_from(parse("real.py:variant=agra_bridge_l8")).bridge_sources == (8,)
    assert wam_config_from(parse("real.py")).bridge_sources == (0, 4, 8, 12, 15, 19, 23, 27)


@pytest.mark.parametrize(
    "overrides,field",
    [
        (("--config.model.bridge_taps=(1, 5, 9)",), "model.bridge_taps"),  # 3 taps cannot feed 8 blocks
        (("--config.model.bridge_taps=(3, 30)",), "model.bridge_taps"),  # past the 28 layers
        (("--config.model.bridge_taps=(3, 3)",), "model.bridge_taps"),
        (("--config.model.agra_layers=(28,)",), "model.agra_layers"),
        (("--config.model.agra_layers=()",), "model.agra_layers"),
    ],
)
def test_impossible_combinations_name_the_field(overrides, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        wam_config_from(parse("real.py", *overrides))


def test_agra_layers_on_a_variant_without_agra_fails():
    with pytest.raises(ConfigError, match=r"model\.agra_layers.*no AGRA"):
        wam_config_from(parse("real.py:variant=wam", "--config.model.agra_layers=(4,)"))


def test_the_variant_chooses_its_target_encoder():
    config = parse("real.py:variant=agra_siglip_l8")  # no hand-set target.kind / target.size
    spec = TargetSpec.from_config(config.target, wam_config_from(config))
    assert spec.kind == "siglip" and spec.dim == 1152 and spec.encoder.num_layers == 27
    spec = TargetSpec.from_config(parse("real.py").target, wam_config_from(parse("real.py")))
    assert spec.kind == "dinov2" and spec.dim == 1024 and spec.encoder.num_layers == 24
    with pytest.raises(ConfigError, match="target.kind"):
        wam_config_from(parse("real.py:variant=agra_siglip_l8", "--config.target.kind=dinov2"))


def test_sim_stage1_is_the_short_adaptation():
    assert config_file("sim", "stage=video_only").train.num_steps == 5_000
    assert config_file("sim", "stage=video_only,regime=few_shot").train.num_steps == 5_000
    assert config_file("sim", "stage=joint").train.num_steps == 80_000
    assert config_file("sim", "regime=few_shot").train.num_steps == 40_000
