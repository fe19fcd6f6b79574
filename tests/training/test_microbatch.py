"""The frozen encoders a few samples per device at a time (``model.frozen_encoder_batch``): each call sees
``samples`` rows per batch shard, the results equal one call over the whole batch, and the real recipe's
miniature gives the same model inputs with the switch on as off (8 fake CPU devices)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agra_jax.bench.synthetic import synthetic_task
from agra_jax.config.base import DEFAULT_RULES
from agra_jax.config.errors import ConfigError
from agra_jax.config.loader import load_config
from agra_jax.training import mesh as mesh_lib
from agra_jax.training.aot import abstract_batch
from agra_jax.training.microbatch import map_per_device
from tests.helpers import fast_jit, rel_err

RULES = (("activation_batch", ("data", "fsdp")),)


def _mesh(data: int, fsdp: int):
    return mesh_lib.make_mesh((data, fsdp, 1, 1), devices=jax.devices()[: data * fsdp])


def test_each_call_sees_its_samples_per_shard_and_the_result_is_unchanged():
    seen = []

    def fn(x):  # per sample: a function of its own row only
        seen.append(x.shape)
        return jnp.sin(x) * jnp.arange(x.shape[1], dtype=x.dtype) + x[:, :1] ** 2

    x = jnp.asarray(np.random.default_rng(0).normal(size=(24, 5)), jnp.float32)  # 4 shards x 6 per device
    mesh = _mesh(2, 2)
    with jax.set_mesh(mesh), nn.logical_axis_rules(RULES):
        sharded = jax.device_put(x, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(("data", "fsdp"))))
        out = jax.jit(lambda a: map_per_device(fn, a, 2, "model.frozen_encoder_batch"))(sharded)
    assert seen == [(8, 5)]  # 2 samples x 4 shards per call (3 calls under lax.map)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(fn(x)))
    # the rows of each shard stay on it: shard 1 holds rows 6..11 of the result
    shard = next(s for s in out.addressable_shards if s.index[0].start == 6)
    np.testing.assert_array_equal(np.asarray(shard.data), np.asarray(fn(x))[6:12])

    with jax.set_mesh(mesh), nn.logical_axis_rules(RULES), pytest.raises(ConfigError, match="does not divide"):
        jax.eval_shape(lambda a: map_per_device(fn, a, 4, "model.frozen_encoder_batch"), x)
    seen.clear()
    jax.eval_shape(lambda a: map_per_device(fn, a, 0, "model.frozen_encoder_batch"), x)
    assert seen == [(24, 5)]  # 0: one call


def test_real_miniature_inputs_equal_with_the_frozen_encoders_chunked(tmp_path, monkeypatch):
    """configs/real.py sets ``frozen_encoder_batch=1``: on 8 devices with 2 samples each the VAE and DINOv2 run in
    two iterations of one sample per device; latents and AGRA targets equal one call over the batch."""
    from agra_jax.training import task as task_lib

    calls = []

    def spy(fn, x, samples, field):
        def recorded(a):
            calls.append(a.shape[0])
            return fn(a)

        return map_per_device(recorded, x, samples, field)

    monkeypatch.setattr(task_lib, "map_per_device", spy)
    inputs = {}
    for chunk in (1, 0):
        cfg = load_config("configs/real.py:scale=tiny", ["--config.train.batch_size=16"])
        assert cfg.model.frozen_encoder_batch == 1  # the recipe's own switch
        with cfg.unlocked():
            cfg.model.frozen_encoder_batch = chunk
        task = synthetic_task(cfg, str(tmp_path / str(chunk)))
        assert task.target is not None and task.target.kind == "dinov2"
        frozen = mesh_lib.unbox(task.init_frozen())
        rng = np.random.default_rng(1)
        batch = {k: jnp.asarray(rng.integers(0, 255, v.shape), v.dtype) for k, v in abstract_batch(task, 16).items()}
        calls.clear()
        with jax.set_mesh(_mesh(1, 8)), nn.logical_axis_rules(DEFAULT_RULES):
            inputs[chunk] = fast_jit(task.model_inputs, frozen, batch)(frozen, batch)
        assert calls == ([8, 8] if chunk else [16, 16])  # VAE, then DINOv2: rows per call
    for key in ("latents", "agra_target"):
        assert rel_err(inputs[1][key], inputs[0][key]) <= 1e-5, key
