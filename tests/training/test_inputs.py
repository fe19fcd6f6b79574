"""No silent random weights (issue 24, item 4): the real and sim recipes refuse to start, before any model or
dataset is opened, when init.video_dit / init.vae / init.target / text.path is empty -- one error naming every
field and the command that produces it; ``init.allow_random=True`` opts out and logs what starts random."""

from __future__ import annotations

import json
import logging

import pytest

from agra_jax.config.errors import MissingInputError, MissingPathError
from agra_jax.training.inputs import check_inputs, missing_inputs
from agra_jax.training.task import build_task
from tests.helpers import config_file

NOWHERE = json.dumps([{"name": "robot", "format": "lerobot", "path": "/nonexistent/robot"}])
COMMANDS = {
    "init.video_dit": "agra_jax.convert to-jax --kind=cosmos",
    "init.vae": "agra_jax.convert to-jax --kind=wan_vae",
    "init.target": "agra_jax.convert to-jax --kind=dinov2",
    "text.path": "agra_jax.data.embed_text",
}


@pytest.mark.parametrize("name", ["real", "sim"])
def test_recipes_refuse_empty_inputs_before_opening_anything(name, tmp_path):
    config = config_file(name, "", f"--config.data.sources={NOWHERE}")
    with pytest.raises(MissingInputError) as err:  # the data path does not exist: checked before it is opened
        build_task(config, str(tmp_path))
    message = str(err.value)
    for field, command in COMMANDS.items():
        assert f"  {field}: " in message and command in message, (field, message)
    assert "--config.init.allow_random=True" in message


def test_allow_random_opts_out_and_logs_what_starts_random(tmp_path, caplog):
    config = config_file("real", "", f"--config.data.sources={NOWHERE}", "--config.init.allow_random=True")
    with caplog.at_level(logging.WARNING, logger="agra_jax.train"):
        check_inputs(config, target_encoder=True)
    assert all(field in caplog.text for field in COMMANDS), caplog.text
    with pytest.raises(MissingPathError, match=r"data.sources\[0\].path=/nonexistent/robot"):  # past the input check
        build_task(config, str(tmp_path))


def test_only_the_inputs_a_run_reads_are_required():
    real = config_file("real")
    assert missing_inputs(real, target_encoder=True) == list(COMMANDS)
    assert missing_inputs(real, target_encoder=False) == ["init.video_dit", "init.vae", "text.path"]  # e.g. no AGRA
    later = config_file("real", "stage=head_finetune", "--config.init.checkpoint=/runs/joint/checkpoints/60000",
                        "--config.text.kind=hashed")  # fmt: skip
    assert missing_inputs(later, target_encoder=False) == ["init.vae"]  # the checkpoint holds the video DiT
    demo = config_file("demo")  # its inputs are shipped: the demo needs no flag
    assert missing_inputs(demo, target_encoder=False) == [] and not demo.init.allow_random
    assert config_file("demo", "target=dinov2").init.allow_random  # its tiny DINOv2 is random by design
