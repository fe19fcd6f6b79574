"""The policy resizes camera images the way training resized the videos: the run's ``data.resize_mode``,
recorded in the checkpoint's assets (issue 24, item 9; before, the policy always stretched)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from agra_jax.data.resize import resize
from agra_jax.policy import Policy, resolve_checkpoint, restore_policy_inputs


@pytest.mark.parametrize("mode", ["stretch", "crop", "pad"])
def test_policy_resizes_with_the_runs_mode(demo_checkpoint, mode):
    step = resolve_checkpoint(demo_checkpoint)
    assert json.load(open(os.path.join(step, "stats", "metadata")))["resize_mode"] == "stretch"  # the demo's
    ck = restore_policy_inputs(step)
    ck["assets"] = dict(ck["assets"], resize_mode=mode)
    policy = Policy(*(ck[k] for k in ("cfg", "params", "vae_cfg", "vae_params", "text_table", "assets", "config")))
    obs = policy.example_observation(2)
    obs["image"] = np.random.default_rng(0).integers(0, 256, (2, 40, 40, 3), dtype=np.uint8)  # square camera
    x = policy.normalized_inputs(obs)
    np.testing.assert_array_equal(x["image"], resize(obs["image"], policy.image_size, mode))
    if mode != "stretch":
        assert not np.array_equal(x["image"], resize(obs["image"], policy.image_size, "stretch"))
