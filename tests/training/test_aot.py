"""The real config's train step lowers on a mocked 8-device mesh with abstract inputs (no allocation)."""

from __future__ import annotations

import pytest

from tests.helpers import config_file as _config


@pytest.fixture(scope="module")
def toy_source(tmp_path_factory):
    from agra_jax.data.normalize import save_stats
    from agra_jax.data.stats import mixture_stats
    from agra_jax.toyworld import write_dataset

    root = tmp_path_factory.mktemp("aot")
    write_dataset(root / "toy", 2, split="id", seed=0)
    source = {"name": "robot", "format": "lerobot", "path": str(root / "toy")}
    save_stats(str(root / "stats.json"), mixture_stats({"sources": [source]}))
    return source, str(root / "stats.json"), str(root)


def test_real_config_lowers_on_8_devices(toy_source):
    from agra_jax.training.aot import lower_train_step
    from agra_jax.training.mesh import make_mesh
    from tests.helpers import build_demo_task

    source, stats, workdir = toy_source
    cfg = _config("real")
    cfg.data.sources = [source]
    cfg.data.stats_path = stats
    cfg.text.kind = "hashed"
    cfg.init.allow_random = True  # no public weights here: lowering needs only the shapes
    task = build_demo_task(cfg, workdir)
    lowered, info = lower_train_step(task, cfg, make_mesh((1, 8, 1, 1)))
    groups = info["params_by_group"]
    assert groups["video_dit"] == 2_059_174_912
    assert 500e6 < groups["bridge"] + groups["action_dit"] < 600e6  # paper: ~500M head
    assert info["frozen_params"] == 126_892_531 + 304_368_640  # Wan2.1 VAE + DINOv2-L/14
    assert info["analytic_tflop_per_step"] > 100  # batch 256 of 17x192x336 clips
    text = lowered.as_text()
    assert "sharding" in text
    # the accelerator target's state is donated (the AOT memory counts it once), though lowered on CPU
    assert "tf.aliasing_output" in text
    print(info)


def test_impossible_combinations_fail_before_compile(toy_source):
    from agra_jax.config.errors import ConfigError
    from tests.helpers import build_demo_task

    source, stats, workdir = toy_source
    cfg = _config("real")
    cfg.data.sources = [source]
    cfg.data.stats_path = stats
    cfg.text.kind = "hashed"
    cfg.init.allow_random = True  # no public weights here: lowering needs only the shapes
    cfg.data.action_horizon = 16  # the model's K is 48
    with pytest.raises(ConfigError, match="action_horizon"):
        build_demo_task(cfg, workdir)
    cfg.data.action_horizon = 48
    cfg.target.kind = "siglip"  # the agra_l8 variant aligns to DINOv2
    with pytest.raises(ConfigError, match="target.kind"):
        build_demo_task(cfg, workdir)
    with pytest.raises(ValueError, match="stage"):
        _config("real", "stage=pretrain")
    with pytest.raises(ValueError, match="unknown"):
        _config("real", "colour=red")


@pytest.mark.parametrize("target", ["segmentation", "dinov2"])
def test_abstract_batch_is_the_loaders_batch(toy_source, target):
    """The AOT batch (memory benchmark, AOT test) has every key, shape and dtype the loader yields."""

    from agra_jax.training.aot import abstract_batch, lower_train_step
    from agra_jax.training.mesh import make_mesh
    from tests.helpers import build_demo_task

    source, stats, workdir = toy_source
    cfg = _config("demo", f"target={target}")
    cfg.toyworld.enabled = False
    cfg.data.sources = [source]
    cfg.data.stats_path = stats
    task = build_demo_task(cfg, workdir)
    real = next(task.data_iterator(3, 0, 1))
    abstract = abstract_batch(task, 3)
    assert {k: (v.shape, v.dtype) for k, v in abstract.items()} == {k: (v.shape, v.dtype) for k, v in real.items()}
    lower_train_step(task, cfg, make_mesh((1, 1, 1, 1)))
