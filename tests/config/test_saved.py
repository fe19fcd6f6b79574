"""The resume diff: every changed field as ``old -> new``, run-length / frequency / hardware fields free."""

from __future__ import annotations

import json

from agra_jax.config.saved import MAY_CHANGE, config_diff, format_diff
from tests.helpers import config_file


def _saved(config) -> dict:
    return json.loads(config.to_json_best_effort())  # what a checkpoint stores


def test_changed_fields_are_listed_old_to_new():
    old = config_file("demo")
    new = config_file("demo", "", "--config.model.lambda_agra=0.5", "--config.optim.action_lr=0.01",
                      '--config.data.sources=[{"name": "other", "format": "lerobot", "path": "/d"}]')  # fmt: skip
    diff = config_diff(_saved(old), new)
    assert set(diff) == {"model.lambda_agra", "optim.action_lr", "data.sources"}
    text = format_diff(diff)
    assert "model.lambda_agra: 0.1 -> 0.5" in text and "optim.action_lr: 0.003 -> 0.01" in text


def test_run_length_and_hardware_fields_may_change():
    old = config_file("demo")
    flags = ["--config.train.num_steps=9000", "--config.train.stop_after=5", "--config.train.checkpoint_every=7",
             "--config.train.log_every=3", "--config.train.keep_last=9", "--config.train.keep_period=50",
             "--config.train.profile_start=4", "--config.train.profile_steps=2", "--config.mesh.data=4",
             "--config.train.allow_config_change=True", "--config.data.num_workers=3"]  # fmt: skip
    assert config_diff(_saved(old), config_file("demo", "", *flags)) == {}
    assert all(f.split("=")[0].removeprefix("--config.") in MAY_CHANGE for f in flags)


def test_field_added_since_the_checkpoint_is_no_change():
    old = _saved(config_file("demo"))
    del old["train"]["allow_config_change"], old["data"]["augment"]  # a checkpoint from before these existed
    assert config_diff(old, config_file("demo")) == {}
    assert config_diff(old, config_file("demo", "", "--config.data.augment=True")) == {"data.augment": (False, True)}
